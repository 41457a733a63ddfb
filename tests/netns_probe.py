"""Bus probes that tests/test_multihost_netns.py runs inside a network namespace (`ip netns exec`).

    python -m tests.netns_probe credentials --endpoint tls/10.202.7.1:7447 --certs DIR --other-certs DIR --password-dir DIR
    python -m tests.netns_probe forge --endpoint ... --certs DIR --password-dir DIR --namespace t --policy reach

Each prints one JSON object as its last line. `credentials` says, for the cluster's own actor
credentials (the control) and for no client certificate, another CA's certificate and a wrong
password, whether a client session could not be opened, with Zenoh's reason (a raw Zenoh config:
no certificate at all is refused by BusConfig before Zenoh is asked). `forge` opens a session with the actor's identity that publishes
weights at version 10^15 on the policy key, and a reader's session on the actors' side of the hub
that counts which weights arrive on `policy/**`: the forged ones (must be none) and the learner's
(the control that the subscriber hears what the hub routes).
"""

from __future__ import annotations

import argparse
import json
import threading
import time
from pathlib import Path

import zenoh

from wire import codec
from wire.bus import BusConfig, declare_data_publisher, open_session
from wire.cli import read_password
from wire.keys import Keys
from wire.messages import PolicyWeights

FORGED_VERSION = 10**15


def refused(endpoint: str, ca: str, cert: str | None = None, key: str | None = None, user: str | None = None,
            password: str | None = None) -> dict:
    """Whether a client session with exactly these credentials could not be opened, and Zenoh's reason."""
    conf = zenoh.Config()
    conf.insert_json5("mode", '"client"')
    conf.insert_json5("connect/endpoints", json.dumps([endpoint]))
    conf.insert_json5("scouting/multicast/enabled", "false")
    tls = {"root_ca_certificate": ca, "verify_name_on_connect": True}
    if cert:
        tls.update(connect_certificate=cert, connect_private_key=key, enable_mtls=True)  # else Zenoh shows none
    conf.insert_json5("transport/link/tls", json.dumps(tls))
    if user:
        conf.insert_json5("transport/auth/usrpwd", json.dumps({"user": user, "password": password}))
    try:
        zenoh.open(conf).close()
    except zenoh.ZError as e:
        return {"refused": True, "error": " ".join(str(e).split())[:300]}
    return {"refused": False}


def credentials(args: argparse.Namespace) -> dict:
    """The cluster's actor credentials (the control), then none, another CA's, and a wrong password."""
    ours, other = Path(args.certs), Path(args.other_certs)
    password = read_password(str(Path(args.password_dir) / "actor.password"))
    actor = dict(ca=str(ours / "ca.pem"), cert=str(ours / "actor.pem"), key=str(ours / "actor.key"), user="actor")
    return {
        "control": refused(args.endpoint, **actor, password=password),
        "no_certificate": refused(args.endpoint, str(ours / "ca.pem"), user="actor", password=password),
        "other_ca": refused(args.endpoint, str(other / "ca.pem"), str(other / "actor.pem"), str(other / "actor.key"),
                            user="actor", password=password),
        "wrong_password": refused(args.endpoint, **actor, password=password + "-wrong"),
    }


def _bus(args: argparse.Namespace, role: str) -> BusConfig:
    certs = Path(args.certs)
    return BusConfig(namespace=args.namespace, mode="client", connect=(args.endpoint,), tls_ca=str(certs / "ca.pem"),
                     tls_cert=str(certs / f"{role}.pem"), tls_key=str(certs / f"{role}.key"), user=role,
                     password=read_password(str(Path(args.password_dir) / f"{role}.password")))


def forge(args: argparse.Namespace) -> dict:
    keys = Keys(args.namespace)
    versions: list[int] = []
    heard_learner = threading.Event()

    def on_weights(sample: zenoh.Sample) -> None:
        try:
            msg = codec.decode(sample.payload.to_bytes())
        except Exception:  # noqa: BLE001 - anything undecodable still counts as something that arrived
            versions.append(-1)
            return
        versions.append(msg.version if isinstance(msg, PolicyWeights) else -1)
        if isinstance(msg, PolicyWeights) and msg.version != FORGED_VERSION:
            heard_learner.set()

    forged = codec.encode(PolicyWeights.from_bytes(args.policy, FORGED_VERSION, FORGED_VERSION, b"forged" * 100))
    with open_session(_bus(args, "reader"), wait_s=20) as reader, open_session(_bus(args, "actor"), wait_s=20) as actor:
        subscriber = reader.declare_subscriber(keys.all_policies(), on_weights)
        publisher = declare_data_publisher(actor, keys.policy(args.policy))  # signed with the actor's certificate
        began = time.monotonic()
        for _ in range(args.puts):
            publisher.put(forged)
            actor.put(keys.policy(args.policy), forged)  # and unsigned
            time.sleep(0.1)  # spread over a second or two, as an attacker's stream would be
        heard_learner.wait(args.wait_learner_s)  # the learner broadcasts every few updates
        time.sleep(1.0)  # anything the hub let through has long arrived by now (loopback-scale latency)
        subscriber.undeclare()
    return {"forged_puts": 2 * args.puts, "forged_seen": versions.count(FORGED_VERSION),
            "learner_versions": sorted({v for v in versions if v not in (FORGED_VERSION, -1)}),
            "undecodable_seen": versions.count(-1), "elapsed_s": round(time.monotonic() - began, 2)}


def main() -> None:
    parser = argparse.ArgumentParser(prog="python -m tests.netns_probe")
    sub = parser.add_subparsers(dest="command", required=True)
    c = sub.add_parser("credentials")
    for name in ("--endpoint", "--certs", "--other-certs", "--password-dir"):
        c.add_argument(name, required=True)
    f = sub.add_parser("forge")
    for name in ("--endpoint", "--certs", "--password-dir", "--namespace", "--policy"):
        f.add_argument(name, required=True)
    f.add_argument("--puts", type=int, default=10)
    f.add_argument("--wait-learner-s", type=float, default=30.0)
    args = parser.parse_args()
    print(json.dumps(credentials(args) if args.command == "credentials" else forge(args)), flush=True)


if __name__ == "__main__":
    main()
