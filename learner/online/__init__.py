"""The online family: SAC / DDPG from demonstrations with R2 and STIR2 (the thesis's chapters 4-5).

config (OnlineConfig, the methods of Table 5.1), networks (the actor network and its safetensors, both
sides: the one definition `online:` actors run), losses, sac (OnlineLearner), replay, r2, trainer
(buffers + updates, whoever collects), loop (its own env, one process), service (episodes from NES,
weights to actors), checkpoint, cage (the cage's tasks as features and sparse rewards), vision (SAC-PVE: a frozen pre-trained
vision encoder as the input, learner.pve), pixels (the end-to-end pixel baseline: SAC training its own
conv encoder from the critic's loss, in one process), main (`flywheel online`). `online:` actors import only
networks, which imports torch, `wire` and the encoder's network definition (learner.pve.networks).
"""
