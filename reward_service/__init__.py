"""Rewards from people: the sketch UI, simulated annotators, reward models, and the service that annotates.

Owns: the reward-sketch web page, the oracle sketcher, reward networks and losses, their training and
metrics, the reward service (train a versioned model per task, annotate every stored episode).
May import: `wire`, the shared image encoder `learner.encoders` and its settings check
(`learner.d4pg.config`), the cage in its experiment script, and storage_service's local reader in
`report` (`flywheel reward-metrics`). Never `deploy`. Imported by: `deploy` and the experiment drivers.
"""
