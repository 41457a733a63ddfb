"""Actor and critic networks of the batch-RL agent (Sec. III, "Agent network architecture", Fig. 7).

Features. State variant (ours, for fast CPU runs): proprio and privileged object state concatenated
(another env's: its recorded 1-D streams, `AgentConfig.streams`), through linear -> layer norm -> tanh. Pixel variant (paper): every camera through its own residual
network and a spatial-softmax keypoint layer (64 (x, y) keypoints, U[-0.1, 0.1] noise on the logits in
training mode only), concatenated with the proprio embedding (linear -> layer norm -> tanh).

Actor: features -> torso (linear + ReLU) -> core -> linear -> tanh, 7 actions in [-1, 1] (another env's
action_dim, in [-1, 1] too: actors scale them to the env's bounds, `learner.d4pg.config.to_env_actions`).
Critic: linear(features) and linear(action) concatenated -> torso (linear + ReLU) -> core -> K logits
(distributional) or 1 value (scalar).

Acme's D4PG stabilisers, off by default (AgentConfig): `layer_norm_torso` makes each torso linear ->
layer norm -> tanh; `policy_head_init_scale` s > 0 draws the policy head's weights from U(-s, s) with a
zero bias, so that the first actions are near 0.

Core. Recurrent: two layer-normalised LSTMs (`LayerNormLSTMCell`, written here: layer norm over the
four gate pre-activations and over the cell before its tanh), unrolled over (B, T) from a zero state,
as the paper trains on sampled sequences. Feed-forward: two linear + ReLU layers of the same width.

All forwards take a dict of (B, T, ...) tensors: vectors float (B, T, D), images uint8 (B, T, H, W, 3).

    policy = Policy(config)
    actions = policy(obs)                               # (B, T, 7)
    action, state = policy.step(obs_t, state)           # one control step for an actor, (B, ...) inputs
    critic = Critic(config)
    out = critic(obs, actions)                          # (B, T, K) logits or (B, T, 1)
"""

from __future__ import annotations

from collections.abc import Mapping

import torch
from torch import nn

from learner.d4pg.config import OBJECT_POSITIONS, PINCH_POS, WRIST_WRENCH, AgentConfig
from learner.encoders import CameraEncoder, vector_embedding
from learner.pve.networks import ImageEncoder

LSTMState = list[tuple[torch.Tensor, torch.Tensor]]
"""Per layer (h, c), each (B, core_dim); an empty list is the zero state."""

IMAGE_FEATURES = "image_features"
"""Observation key of a frozen image encoder's features of every camera, (B, T, K x F) float32: where an
observation holds them (`ObservationEncoder.with_image_features`), the networks read them instead of
encoding the frames again. No camera or stream has this name (the pixel variant reads the cage's cameras)."""


def streams_vector(obs: Mapping[str, torch.Tensor], streams: tuple[tuple[str, int], ...]) -> torch.Tensor:
    """The named streams' (..., width) values concatenated in order -> (..., sum of widths) float32: the state
    variant's input vector of another env (`AgentConfig.streams`)."""
    return torch.cat([obs[name].to(torch.float32) for name, _ in streams], dim=-1)


def state_vector(proprio: torch.Tensor, privileged: torch.Tensor, state_inputs: str) -> torch.Tensor:
    """(..., proprio_dim), (..., privileged_dim) -> (..., state_dim) float32 input of the state variant."""
    proprio, privileged = proprio.to(torch.float32), privileged.to(torch.float32)
    if state_inputs == "raw":
        return torch.cat((proprio, privileged), dim=-1)
    pinch = proprio[..., PINCH_POS]
    relative = [privileged[..., s] - pinch for s in OBJECT_POSITIONS]
    kept = torch.cat((proprio[..., :WRIST_WRENCH.start], proprio[..., WRIST_WRENCH.stop:]), dim=-1)
    return torch.cat((kept, privileged, *relative), dim=-1)


class ObservationEncoder(nn.Module):
    """dict of (B, T, ...) observations -> (B, T, feature_dim) joint features."""

    def __init__(self, config: AgentConfig) -> None:
        super().__init__()
        self.config = config
        self.image_encoder: ImageEncoder | None = None
        if config.variant == "state":
            self.cameras = nn.ModuleDict()
            vector_dim = config.state_dim
        elif config.image_encoder is not None:  # SAC-PVE's frozen encoder, one for every camera
            self.cameras = nn.ModuleDict()
            self.image_encoder = ImageEncoder(config.image_encoder).eval().requires_grad_(False)
            vector_dim = config.proprio_dim
        else:
            self.cameras = nn.ModuleDict(
                {cam: CameraEncoder(config.resnet_channels, config.keypoints, config.logit_noise) for cam in config.cameras}
            )
            vector_dim = config.proprio_dim
        self.embed = vector_embedding(vector_dim, config.embed_dim)
        if config.normalise_inputs and config.variant == "state":  # weights, so that actors standardise alike
            self.register_buffer("vector_mean", torch.zeros(vector_dim))
            self.register_buffer("vector_std", torch.ones(vector_dim))
        per_camera = config.image_encoder.feature_dim if self.image_encoder is not None else 2 * config.keypoints
        self.feature_dim = config.embed_dim + per_camera * (len(config.cameras) if config.variant == "pixel" else 0)

    def train(self, mode: bool = True) -> ObservationEncoder:
        super().train(mode)
        if self.image_encoder is not None:  # frozen: always as it was trained to be used
            self.image_encoder.eval()
        return self

    def forward(self, obs: Mapping[str, torch.Tensor]) -> torch.Tensor:
        b, t = obs[self.config.input_keys[-1]].shape[:2]
        if self.config.streams:
            vector = streams_vector(obs, self.config.streams)
            if self.config.normalise_inputs:
                vector = (vector - self.vector_mean) / self.vector_std
        elif self.config.variant == "state":
            vector = state_vector(obs["proprio"], obs["privileged"], self.config.state_inputs)
            if self.config.normalise_inputs:
                vector = (vector - self.vector_mean) / self.vector_std
        else:
            vector = obs["proprio"].to(torch.float32)
        features = [self.embed(vector)]  # (B, T, embed_dim)
        if self.image_encoder is not None:
            encoded = obs.get(IMAGE_FEATURES)
            features.append(self.encode_cameras(obs) if encoded is None else encoded)  # (B, T, K x feature_dim)
        for cam, encoder in self.cameras.items():
            image = obs[cam]
            features.append(encoder(image.reshape(b * t, *image.shape[2:])).reshape(b, t, -1))  # (B, T, 2K)
        return torch.cat(features, dim=-1)

    def encode_cameras(self, obs: Mapping[str, torch.Tensor]) -> torch.Tensor:
        """The frozen image encoder's features of each camera's frames (B, T, H, W, 3) uint8, in the config's
        camera order: (B, T, K x feature_dim), without gradient."""
        encoded = []
        with torch.no_grad():  # frozen: nothing the agent learns reaches it
            for cam in self.config.cameras:
                image = obs[cam]
                b, t = image.shape[:2]
                encoded.append(self.image_encoder.encode(image.reshape(b * t, *image.shape[2:])).reshape(b, t, -1))
        return torch.cat(encoded, dim=-1)

    def with_image_features(self, obs: Mapping[str, torch.Tensor]) -> dict[str, torch.Tensor]:
        """`obs` with its frames replaced by their features (`IMAGE_FEATURES`, `encode_cameras`): what every
        network sharing this frozen encoder's weights reads as it would the frames, for the encoder's cost once."""
        return {**{k: v for k, v in obs.items() if k not in self.config.cameras}, IMAGE_FEATURES: self.encode_cameras(obs)}


class LayerNormLSTMCell(nn.Module):
    """LSTM cell with layer norm on the gate pre-activations and on the cell (Ba et al. 2016)."""

    def __init__(self, input_dim: int, hidden_dim: int) -> None:
        super().__init__()
        self.hidden_dim = hidden_dim
        self.linear = nn.Linear(input_dim + hidden_dim, 4 * hidden_dim)
        self.gate_norm = nn.LayerNorm(4 * hidden_dim)
        self.cell_norm = nn.LayerNorm(hidden_dim)

    def forward(
        self, x: torch.Tensor, state: tuple[torch.Tensor, torch.Tensor]
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """x (N, input_dim), state (h, c) each (N, hidden) -> new (h, c)."""
        h, c = state
        i, f, g, o = self.gate_norm(self.linear(torch.cat((x, h), dim=-1))).chunk(4, dim=-1)
        c = torch.sigmoid(f + 1.0) * c + torch.sigmoid(i) * torch.tanh(g)  # forget bias 1: remember at init
        h = torch.sigmoid(o) * torch.tanh(self.cell_norm(c))
        return h, c


class RecurrentCore(nn.Module):
    """Two stacked layer-normalised LSTMs unrolled over time from a given (default zero) state."""

    def __init__(self, input_dim: int, hidden_dim: int, layers: int = 2) -> None:
        super().__init__()
        self.hidden_dim = hidden_dim
        self.cells = nn.ModuleList(
            [LayerNormLSTMCell(input_dim if i == 0 else hidden_dim, hidden_dim) for i in range(layers)]
        )

    def zero_state(self, batch: int, like: torch.Tensor) -> LSTMState:
        zeros = like.new_zeros(batch, self.hidden_dim)
        return [(zeros, zeros) for _ in self.cells]

    def step(self, x: torch.Tensor, state: LSTMState) -> tuple[torch.Tensor, LSTMState]:
        """x (N, input_dim) -> output (N, hidden), next state."""
        if not state:
            state = self.zero_state(x.shape[0], x)
        new_state = []
        for cell, layer_state in zip(self.cells, state):
            h, c = cell(x, layer_state)
            new_state.append((h, c))
            x = h
        return x, new_state

    def unroll(self, x: torch.Tensor) -> tuple[torch.Tensor, list[LSTMState]]:
        """x (B, T, input_dim) from the zero state -> outputs (B, T, hidden), and the state before each step."""
        state = self.zero_state(x.shape[0], x)
        outputs, before = [], []
        for t in range(x.shape[1]):
            before.append(state)
            out, state = self.step(x[:, t], state)
            outputs.append(out)
        return torch.stack(outputs, dim=1), before

    def step_from(self, x: torch.Tensor, before: list[LSTMState]) -> torch.Tensor:
        """One step at every t from the state `before[t]`: x (B, T, input_dim) -> (B, T, hidden).

        Used to evaluate the critic at a substituted action a (the policy's) while its state h_t comes
        from the real history (x_<t, a_<t), i.e. Q(x_t, h_t, a) of the paper; the T steps run as one batch.
        """
        b, t = x.shape[:2]
        state = [
            (torch.stack([s[i][0] for s in before], dim=1).reshape(b * t, -1),
             torch.stack([s[i][1] for s in before], dim=1).reshape(b * t, -1))
            for i in range(len(self.cells))
        ]
        out, _ = self.step(x.reshape(b * t, -1), state)
        return out.reshape(b, t, -1)


def torso_layer(input_dim: int, output_dim: int, layer_norm: bool) -> nn.Sequential:
    """linear -> ReLU (the paper's), or linear -> layer norm -> tanh (AgentConfig.layer_norm_torso).

    Either way the linear is `0.*`, so the default's parameter names are those of every earlier checkpoint.
    """
    if layer_norm:
        return nn.Sequential(nn.Linear(input_dim, output_dim), nn.LayerNorm(output_dim), nn.Tanh())
    return nn.Sequential(nn.Linear(input_dim, output_dim), nn.ReLU())


def feedforward_core(input_dim: int, hidden_dim: int) -> nn.Sequential:
    """The feed-forward stand-in for the LSTMs: two linear + ReLU layers."""
    return nn.Sequential(nn.Linear(input_dim, hidden_dim), nn.ReLU(), nn.Linear(hidden_dim, hidden_dim), nn.ReLU())


class Policy(nn.Module):
    """Deterministic tanh-squashed actor pi(x, h) -> a in [-1, 1]^action_dim."""

    def __init__(self, config: AgentConfig) -> None:
        super().__init__()
        self.config = config
        self.encoder = ObservationEncoder(config)
        self.torso = torso_layer(self.encoder.feature_dim, config.torso_dim, config.layer_norm_torso)
        if config.recurrent:
            self.core: nn.Module = RecurrentCore(config.torso_dim, config.core_dim)
        else:
            self.core = feedforward_core(config.torso_dim, config.core_dim)
        self.head = nn.Linear(config.core_dim, config.action_dim)
        if config.policy_head_init_scale > 0:  # near-zero first actions: |a_i| <= s * sum_j |core output_j|
            nn.init.uniform_(self.head.weight, -config.policy_head_init_scale, config.policy_head_init_scale)
            nn.init.zeros_(self.head.bias)
        keep = torch.ones(config.action_dim)
        keep[list(config.held_actions)] = 0.0
        self.register_buffer("keep", keep, persistent=False)  # (A,): 0 at held actions; not in the weights

    def forward(self, obs: Mapping[str, torch.Tensor]) -> torch.Tensor:
        """obs (B, T, ...) -> actions (B, T, action_dim), recurrent state from zero at t = 0."""
        x = self.torso(self.encoder(obs))
        x = self.core.unroll(x)[0] if self.config.recurrent else self.core(x)
        return torch.tanh(self.head(x)) * self.keep

    def step(self, obs: Mapping[str, torch.Tensor], state: LSTMState | None = None) -> tuple[torch.Tensor, LSTMState]:
        """One control step: obs (B, ...) -> action (B, action_dim) and the next state ([] for a zero start).

        The feed-forward policy returns an empty state.
        """
        x = self.torso(self.encoder({k: v.unsqueeze(1) for k, v in obs.items()}))[:, 0]  # (B, torso_dim)
        if self.config.recurrent:
            x, state = self.core.step(x, state or [])
        else:
            x, state = self.core(x), []
        return torch.tanh(self.head(x)) * self.keep, state


class Critic(nn.Module):
    """Q(x, h, a): K categorical logits (distributional) or 1 value (scalar) per step."""

    def __init__(self, config: AgentConfig) -> None:
        super().__init__()
        self.config = config
        self.encoder = ObservationEncoder(config)
        self.feature_proj = nn.Linear(self.encoder.feature_dim, config.torso_dim)
        self.action_proj = nn.Linear(config.action_dim, config.torso_dim)
        self.torso = torso_layer(2 * config.torso_dim, config.torso_dim, config.layer_norm_torso)
        if config.recurrent:
            self.core: nn.Module = RecurrentCore(config.torso_dim, config.core_dim)
        else:
            self.core = feedforward_core(config.torso_dim, config.core_dim)
        self.head = nn.Linear(config.core_dim, config.num_atoms if config.distributional else 1)

    def _inputs(self, features: torch.Tensor, actions: torch.Tensor) -> torch.Tensor:
        return self.torso(torch.cat((self.feature_proj(features), self.action_proj(actions)), dim=-1))

    def forward(
        self, obs: Mapping[str, torch.Tensor], actions: torch.Tensor, eval_actions: torch.Tensor | None = None
    ) -> torch.Tensor:
        """obs (B, T, ...), actions (B, T, A) -> (B, T, K) logits or (B, T, 1) values.

        The recurrent state at t is unrolled from zero over the history (x_<t, actions_<t). With
        eval_actions (B, T, A) the output at t is Q(x_t, h_t, eval_actions_t), e.g. the policy's action,
        instead of Q(x_t, h_t, actions_t); the features and the history then carry no gradient (the DPG
        actor loss needs dQ/da only), so gradients flow through eval_actions and the last step alone.
        """
        if eval_actions is None:
            features = self.encoder(obs)  # (B, T, F)
            x = self._inputs(features, actions)
            out = self.core.unroll(x)[0] if self.config.recurrent else self.core(x)
            return self.head(out)
        with torch.no_grad():
            features = self.encoder(obs)
            before = self.core.unroll(self._inputs(features, actions))[1] if self.config.recurrent else None
        x = self._inputs(features, eval_actions)
        out = self.core.step_from(x, before) if self.config.recurrent else self.core(x)
        return self.head(out)
