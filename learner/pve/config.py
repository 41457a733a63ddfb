"""Settings of the pre-trained vision encoder (SAC-PVE): the network and its losses, and how to train it.

Both are frozen dataclasses validated on construction, with a JSON round trip (`to_json_dict` /
`from_json_dict`): an encoder's file carries its `EncoderConfig`, so whoever loads it rebuilds exactly
that network. Checked without torch.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import asdict, dataclass

NUM_CLASSES = 6
"""The cage's segmentation classes (actors.cage.labels.SEGMENTATION_CLASSES): background, floor_walls,
table, robot, gripper, objects. The thesis has five; the cage adds background (what sees the sky)."""
OBJECTS_CLASS = 5
"""Id of the objects class in the cage's segmentation (actors.cage.labels.OBJECTS)."""
CAMERAS = ("front_left", "back_left", "wrist")
"""The cage's cameras."""
REGRESSION_STREAMS = ("privileged", "proprio")
"""Vector streams the state-regression head may predict."""


class _JsonConfig:
    def to_json_dict(self) -> dict:
        return {k: list(v) if isinstance(v, tuple) else v for k, v in asdict(self).items()}

    @classmethod
    def from_json_dict(cls, d: Mapping):
        if not isinstance(d, Mapping):
            raise ValueError(f"{cls.__name__} must be a JSON object, got {type(d).__name__}")
        unknown = set(d) - set(cls.__dataclass_fields__)
        if unknown:
            raise ValueError(f"unknown {cls.__name__} fields {sorted(unknown)}")
        return cls(**{k: tuple(v) if isinstance(v, list) else v for k, v in d.items()})


def _positive_ints(name: str, values: tuple) -> None:
    if not values or not all(isinstance(v, int) and not isinstance(v, bool) and v > 0 for v in values):
        raise ValueError(f"{name} must be a non-empty tuple of positive integers, got {values!r}")


def _positive_int(name: str, value) -> None:
    if not isinstance(value, int) or isinstance(value, bool) or value < 1:
        raise ValueError(f"{name} must be a positive integer, got {value!r}")


def _non_negative(name: str, value) -> None:
    if not isinstance(value, (int, float)) or isinstance(value, bool) or not 0 <= value < float("inf"):
        raise ValueError(f"{name} must be a finite number >= 0, got {value!r}")


@dataclass(frozen=True)
class EncoderConfig(_JsonConfig):
    """The encoder, its three decoders and regression head, and the weights of eq. 6.5's four losses."""

    cameras: tuple[str, ...] = ("front_left", "wrist")
    """Cameras it reads, each through the one shared encoder (the thesis: a front and a wrist camera)."""
    image_size: int = 64
    """Every camera's image is resized to image_size x image_size (RGB by area averaging, depth and
    segmentation by nearest pixel) before the encoder sees it; decoders predict at this size."""
    channels: tuple[int, ...] = (16, 32, 64)
    """Encoder stages: each a stride-2 3x3 conv to this width, then `blocks` residual blocks."""
    blocks: int = 1
    """Residual blocks per encoder stage (the decoder has one per stage)."""
    feature_dim: int = 32
    """Width of one camera's encoded feature vector (the thesis: 32); the agent's image state is the
    cameras' vectors concatenated (len(cameras) x feature_dim)."""
    regression_streams: tuple[str, ...] = ("privileged",)
    """Vector streams the MLP head regresses from all cameras' features: "privileged" (the objects' state)
    and optionally "proprio" (the thesis regresses both)."""
    regression_dim: int = 1
    """Length of the regression target (the streams concatenated); set from the episodes when training."""
    regression_hidden: int = 256
    """Hidden width of the two-layer regression MLP."""
    num_classes: int = NUM_CLASSES
    """Segmentation classes (the cage's six)."""
    object_class: int = OBJECTS_CLASS
    """The class the losses favour: weighted in the cross entropy, masking depth and auto-encoding."""
    object_weight: float = 10.0
    """Cross-entropy weight of the object class; every other class weighs 1 (the thesis: 10)."""
    depth_mu: float = 0.1
    """mu of eq. 6.2: a non-object pixel's depth error weighs mu, an object pixel's 1 (the thesis: 0.1)."""
    depth_clip_m: float = 3.0
    """Depth targets are clipped to this many metres (a pixel that sees nothing reads the far plane, ~38 m)."""
    lambda_rgb: float = 30.0
    """Weight of the object-masked auto-encoding loss in eq. 6.5 (the thesis gives no value)."""
    lambda_depth: float = 10.0
    """Weight of the depth loss in eq. 6.5 (the thesis gives no value)."""
    lambda_segm: float = 1.0
    """Weight of the segmentation loss in eq. 6.5 (the thesis gives no value)."""

    def __post_init__(self) -> None:
        object.__setattr__(self, "cameras", tuple(self.cameras))
        object.__setattr__(self, "channels", tuple(self.channels))
        object.__setattr__(self, "regression_streams", tuple(self.regression_streams))
        if not self.cameras or len(set(self.cameras)) != len(self.cameras) or not set(self.cameras) <= set(CAMERAS):
            raise ValueError(f"cameras must be distinct ones of {CAMERAS}, got {self.cameras!r}")
        _positive_ints("channels", self.channels)
        for name in ("blocks", "feature_dim", "regression_dim", "regression_hidden", "image_size"):
            _positive_int(name, getattr(self, name))
        if self.image_size % 2 ** len(self.channels) or self.image_size > 512:
            raise ValueError(f"image_size {self.image_size} must be at most 512 and divisible by 2^{len(self.channels)} "
                             f"(one halving per encoder stage)")
        if (not self.regression_streams or len(set(self.regression_streams)) != len(self.regression_streams)
                or not set(self.regression_streams) <= set(REGRESSION_STREAMS)):
            raise ValueError(f"regression_streams must be distinct ones of {REGRESSION_STREAMS}, got {self.regression_streams!r}")
        _positive_int("num_classes", self.num_classes)
        if not isinstance(self.object_class, int) or not 0 <= self.object_class < self.num_classes:
            raise ValueError(f"object_class must be a class id below num_classes {self.num_classes}, got {self.object_class!r}")
        for name in ("object_weight", "depth_mu", "lambda_rgb", "lambda_depth", "lambda_segm"):
            _non_negative(name, getattr(self, name))
        if self.depth_mu > 1:
            raise ValueError(f"depth_mu must lie in [0, 1], got {self.depth_mu}")
        if not isinstance(self.depth_clip_m, (int, float)) or not 0 < self.depth_clip_m < 1000:
            raise ValueError(f"depth_clip_m must lie in (0, 1000) m, got {self.depth_clip_m!r}")

    @property
    def image_state_dim(self) -> int:
        """Length of the image state the agent reads: every camera's feature vector, concatenated."""
        return len(self.cameras) * self.feature_dim


@dataclass(frozen=True)
class TrainConfig(_JsonConfig):
    """How to train an encoder (the network is EncoderConfig)."""

    steps: int = 2000
    """Gradient steps."""
    batch_size: int = 32
    """Frames per mini-batch (each with every camera's image)."""
    learning_rate: float = 1e-3
    """Adam step size."""
    val_fraction: float = 0.1
    """Fraction of the distinct episodes held out for validation (at least one if there are two)."""
    eval_every: int = 100
    """Steps between validation losses (and progress lines)."""
    max_frames: int = 20_000
    """Frames kept at most, spread evenly over the selected episodes (memory: ~8 kB per camera frame at 32 x 32)."""
    seed: int = 0
    """Seeds the split, the initial weights and the mini-batches."""

    def __post_init__(self) -> None:
        for name in ("steps", "batch_size", "eval_every", "max_frames"):
            _positive_int(name, getattr(self, name))
        if not isinstance(self.learning_rate, (int, float)) or not 0 < self.learning_rate < 1:
            raise ValueError(f"learning_rate must lie in (0, 1), got {self.learning_rate!r}")
        if not isinstance(self.val_fraction, (int, float)) or not 0 <= self.val_fraction < 1:
            raise ValueError(f"val_fraction must lie in [0, 1), got {self.val_fraction!r}")
        if not isinstance(self.seed, int) or isinstance(self.seed, bool):
            raise ValueError(f"seed must be an integer, got {self.seed!r}")
