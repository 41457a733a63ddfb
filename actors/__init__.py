"""Actors: the simulated cage and everything that acts in it.

Owns: the cage (`actors.cage`: MJCF, tasks, evaluation sets, the Gymnasium env), policies (scripted
experts, the random watcher, `agent:` and `online:` running the learners' broadcast weights),
the episode runner, the actor process and its durable spool, evaluation, teleoperation.
May import: `wire`, and the learners' network definitions only (`learner.d4pg.networks`, `.config`,
`.weights`; `learner.online.networks`), so actor and learner cannot drift. Never `deploy`.
Imported by: the learners and services that run the cage (experts, evaluation, benches), and `deploy`.
"""
