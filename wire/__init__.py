"""The wire: what every Flywheel process speaks, and nothing else.

Owns: messages (typed, frozen, self-validating), errors (WireError, naming the field), codec (binary, versioned, never pickle), keys (every
Zenoh key expression), bus (the Zenoh configuration, its TLS / usrpwd settings and publishing rules), access
(the roles and the hub's access control rules, docs/SECURITY.md), signing (acks and weights signed
with the sender's certificate key), cli (the bus flags and the
stop-on-signal every service shares), episode_file (the MCAP layout of one episode), policy_weights
(the weights format and its checks), batches (training batches on the bus), nes (the client of NES's
queryables), telemetry (the live Rerun log). docs/PROTOCOL.md is the normative description.
May import: the standard library, zenoh, numpy, mcap, protobuf, rerun, cryptography (wire.signing,
only when certificates are used); never torch, never another
Flywheel package. Imported by every other package; it is the ground floor.
"""

from wire.bus import BusConfig, declare_data_publisher, open_session, put_data
from wire.codec import CODEC_VERSION, decode, encode, peek_kind
from wire.errors import WireError
from wire.keys import Keys
from wire.messages import (
    Ack,
    AckStatus,
    Actor,
    EndReason,
    EpisodeEnd,
    EpisodeStart,
    EpisodeType,
    Error,
    Message,
    PolicyWeights,
    StepBatch,
    StepType,
    StreamSpec,
    TrainingBatch,
    check_batch_matches_start,
)

__all__ = [
    "Ack", "AckStatus", "Actor", "BusConfig", "CODEC_VERSION", "EndReason", "EpisodeEnd", "EpisodeStart",
    "EpisodeType", "Error", "Keys", "Message", "PolicyWeights", "StepBatch", "StepType", "StreamSpec", "TrainingBatch",
    "WireError", "check_batch_matches_start", "declare_data_publisher", "decode", "encode", "open_session",
    "peek_kind", "put_data",
]
