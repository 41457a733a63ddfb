"""Roles on the bus, and the Zenoh access control rules that confine each role to its keys.

A process proves its role with its TLS certificate (subject CN = the role, made by `flywheel certs`)
and/or a Zenoh user name (usrpwd; the user name is the role). The hub, which every other process
connects to, enforces the rules on what it receives (`ingress`) and so on what it routes:

- everything under `flywheel/<ns>/` is open to every role (subscribe, query, liveliness, status);
- only learners put on policy keys and answer the latest-policy query;
- only actors and teleop put episode data;
- only storage puts acks and answers NES queries (`nes/**`);
- only storage, learners, reward and readers record into NES (`nes/record`: policy lineage, sketches,
  reward models, annotations);
- readers (sketch UI, query, eval, `flywheel up`'s status board) put nothing;
- nothing outside the namespace is allowed, and a process that proves no role (no certificate, no
  user) matches no subject and is allowed nothing.

Zenoh decides explicit deny > explicit allow > default, so one allow rule for the namespace plus deny
rules per guarded key is enough. A deny rule matches a message whose key lies inside the rule's key
expression; Zenoh does not match a wider declaration (a queryable on `flywheel/<ns>/**`) against a
narrower rule, which is why answering is denied on `reply` as well as `declare_queryable`.
"""

from __future__ import annotations

ROLES = ("storage", "learner", "actor", "reward", "teleop", "reader")
"""Every role that holds a certificate; the certificate's common name is the role."""

MESSAGES = ("put", "delete", "declare_subscriber", "query", "declare_queryable", "reply",
            "liveliness_token", "declare_liveliness_subscriber", "liveliness_query")
"""The message kinds Zenoh 1.x's access control filters."""

WRITE = ("put", "delete")
ANSWER = ("declare_queryable", "reply")

GUARDS: tuple[tuple[str, tuple[str, ...], str, tuple[str, ...]], ...] = (
    # (rule id, messages, key under flywheel/<ns>/, the roles allowed them)
    ("policy", WRITE + ANSWER, "policy/*", ("learner",)),
    ("episodes", WRITE, "episodes/**", ("actor", "teleop")),
    ("acks", WRITE, "acks/**", ("storage",)),
    ("nes-answers", ANSWER, "nes/**", ("storage",)),
    ("nes-record", ("query",), "nes/record", ("storage", "learner", "reward", "reader")),
    ("readers-put-nothing", WRITE, "**", tuple(r for r in ROLES if r != "reader")),
)


def roles_allowed(rule_id: str) -> tuple[str, ...]:
    """The roles a guard of `GUARDS` allows (e.g. "episodes": who may put episode data); storage applies
    the same rules to the signer of what it stores (wire.signing), above Zenoh's access control."""
    for guard_id, _, _, allowed in GUARDS:
        if guard_id == rule_id:
            return allowed
    raise KeyError(rule_id)


def access_control_config(namespace: str, *, by_certificate: bool, by_username: bool) -> dict:
    """Zenoh's `access_control` section for a hub serving `namespace`.

    A role's subject is its certificate's common name (`by_certificate`), its usrpwd user name
    (`by_username`), or both at once (Zenoh ANDs the two lists of one subject).
    """
    if not (by_certificate or by_username):
        raise ValueError("access control tells roles apart by certificate or user name: give TLS or usrpwd settings")
    prefix = f"flywheel/{namespace}"
    rules = [{"id": "namespace", "permission": "allow", "flows": ["ingress", "egress"], "messages": list(MESSAGES),
              "key_exprs": [f"{prefix}/**"]}]
    policies = [{"id": "namespace", "rules": ["namespace"], "subjects": list(ROLES)}]
    for rule_id, messages, key, allowed in GUARDS:
        rules.append({"id": rule_id, "permission": "deny", "flows": ["ingress"], "messages": list(messages),
                      "key_exprs": [f"{prefix}/{key}"]})
        policies.append({"id": rule_id, "rules": [rule_id], "subjects": [r for r in ROLES if r not in allowed]})
    subjects = []
    for role in ROLES:
        subject: dict = {"id": role}
        if by_certificate:
            subject["cert_common_names"] = [role]
        if by_username:
            subject["usernames"] = [role]
        subjects.append(subject)
    return {"enabled": True, "default_permission": "deny", "rules": rules, "subjects": subjects, "policies": policies}
