"""The learners, one sub-package per family, and what the families truly share.

Families: `learner.d4pg` (the paper's batch RL from NES) and `learner.online` (SAC / DDPG from
demonstrations with R2 and STIR2). Shared here: `checkpoint` (the atomic checkpoint directory),
`weights` (the torch side of the weights format), `rate_limiter` (samples per inserted step),
`encoders` (the image encoder the D4PG agent and the reward models share). Experiment drivers and
their shell scripts live apart, in `learner.experiments`; nothing in the library imports them.
May import: `wire`, torch, the cage and its scripted experts (`actors`; the broadcast benchmark also
the `agent:` policy); the experiment drivers also `storage_service` and reward_service's plotting.
Never `deploy`. Imported by: actors (network definitions only), the reward service (`encoders` and
`d4pg.config`'s camera check), `deploy`.
"""
