"""The thesis's pre-trained vision encoder (SAC-PVE, chapter 6 of "Reinforcement Learning from
Demonstrations"): one ResNet-style encoder learnt from segmentation, depth, object-masked auto-encoding
and state regression on the cage's labelled episodes, to be frozen under an agent's networks.

config.py (EncoderConfig, TrainConfig), networks.py (PveModel), losses.py (eq. 6.1-6.5), training.py
(frames, training, versioned files), plots.py, main.py (`flywheel encoder train`), bench.py
(`flywheel bench encoder`). docs/PVE.md is the user's page.
"""
