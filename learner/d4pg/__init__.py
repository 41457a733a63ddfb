"""The batch-RL family: the paper's D4PG agent, trained offline from fixed-ratio batches streamed out of NES.

config (AgentConfig), networks (Policy, Critic: the one definition actors run too), losses, learning
(D4PGLearner), data (TrainingBatch -> tensors), checkpoint, weights (the policy's safetensors, both
sides), service and main (`flywheel learner`), bench and bench_broadcast. `agent:` actors import only
config, networks and weights, which import torch, the shared `learner.encoders` and `wire`.
"""
