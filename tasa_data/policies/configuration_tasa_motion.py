"""Configuration of the TaSA motion LSTM (phase 2, paper Table II) as a lerobot plugin policy.

Variants (inputs per tick, sizes from the hand profile): `rt_self` [q, s_hat, T] (the paper's st-rnn),
`rt_only` [q, T] (t-rnn), `rt_ext` [q, T, T - s_hat] (explicit external touch, the paper's future work).
Outputs [T_hat_{t+1}, q_hat_{t+1}, q_hat_cmd_{t+1}]. s_hat comes from a frozen self-touch checkpoint.
"""

from __future__ import annotations

from dataclasses import dataclass, field

from lerobot.configs.policies import PreTrainedConfig
from lerobot.configs.types import NormalizationMode
from lerobot.optim.optimizers import AdamConfig

from tasa_data.hand import MOTION_VARIANTS
from tasa_data.policies.configuration_tasa_selftouch import HandFields, check_minmax

SELFTOUCH_SOURCES = ("predicted", "measured")
SELFTOUCH_COMMANDS = ("predicted", "recorded")


def _default_minmax() -> dict[str, NormalizationMode]:
    return {"STATE": NormalizationMode.MIN_MAX, "ACTION": NormalizationMode.MIN_MAX}


@PreTrainedConfig.register_subclass("tasa_motion")
@dataclass
class TasaMotionConfig(HandFields, PreTrainedConfig):
    """LSTMCell(hidden 100) + Linear(100->128) ReLU Linear(128->n_tactile + 2 n) (Table II)."""

    variant: str = "rt_self"
    hidden_dim: int = 100
    decoder_dim: int = 128
    # A trained tasa_selftouch checkpoint (pretrained_model folder); needed by rt_self and rt_ext. Its
    # weights are copied in frozen, so the motion checkpoint is self-contained afterwards.
    selftouch_path: str | None = None
    # Architecture of the embedded FCN, filled from the checkpoint (leave unset).
    selftouch_encoder_dims: list[int] | None = None
    selftouch_decoder_dims: list[int] | None = None
    selftouch_pairing: str | None = None
    # "predicted": s_hat_{t+1} = FCN(q_hat_{t+1}, the command in force at t+1) on the model's own predicted
    # joints (the paper's closed loop); "measured": s_hat_t = FCN(q_t, the command in force at t) on the sensors.
    selftouch_source: str = "predicted"
    # The command in force at t+1 (the one emitted at t) that the closed loop's FCN gets while training:
    # "predicted", the model's own q_hat_cmd_{t+1}, as the paper's s_hat_{t+1} = f(q_hat_{t+1}, q_hat_des) and as
    # at inference; "recorded", the demonstration's action[t+1] (teacher-forced; inference still feeds the
    # model's own command, so training and deployment then differ). docs/training.md, "Command pairing".
    selftouch_command: str = "predicted"
    # Loss weights per modality of the next-step prediction.
    tactile_loss_weight: float = 1.0
    state_loss_weight: float = 1.0
    action_loss_weight: float = 1.0
    # Gaussian noise (std, normalised units) on the sensor inputs q and T during training only.
    input_noise_std: float = 0.05
    # x = a * sensor + (1 - a) * prediction for q and T; 1.0 = teacher forcing. train_mix while training,
    # inference_mix in select_action.
    train_mix: float = 1.0
    inference_mix: float = 1.0
    # Window length when stock lerobot-train feeds sequences (tasa-train uses whole episodes).
    sequence_length: int = 32
    normalization_mapping: dict[str, NormalizationMode] = field(default_factory=_default_minmax)
    optimizer_lr: float = 1e-3
    optimizer_grad_clip_norm: float = 10.0

    def __post_init__(self) -> None:
        super().__post_init__()
        if self.variant not in MOTION_VARIANTS:
            raise ValueError(f"tasa_motion: variant {self.variant!r} must be one of {MOTION_VARIANTS}")
        if self.selftouch_source not in SELFTOUCH_SOURCES:
            raise ValueError(f"tasa_motion: selftouch_source must be one of {SELFTOUCH_SOURCES}")
        if self.selftouch_command not in SELFTOUCH_COMMANDS:
            raise ValueError(f"tasa_motion: selftouch_command must be one of {SELFTOUCH_COMMANDS}")
        for name in ("train_mix", "inference_mix"):
            if not 0.0 <= getattr(self, name) <= 1.0:
                raise ValueError(f"tasa_motion: {name} must be in [0, 1], got {getattr(self, name)}")
        if self.sequence_length < 2:
            raise ValueError("tasa_motion: sequence_length must be at least 2 (next-step targets)")
        self.profile  # noqa: B018
        check_minmax(self.normalization_mapping, "tasa_motion")

    @property
    def uses_selftouch(self) -> bool:
        return self.variant in ("rt_self", "rt_ext")

    @property
    def input_dim(self) -> int:
        return self.profile.motion_input_dim(self.variant)

    @property
    def output_dim(self) -> int:
        return self.profile.motion_output_dim

    def get_optimizer_preset(self) -> AdamConfig:
        return AdamConfig(lr=self.optimizer_lr, grad_clip_norm=self.optimizer_grad_clip_norm)

    def get_scheduler_preset(self) -> None:
        return None

    def validate_features(self) -> None:
        self.check_features("tasa_motion")

    @property
    def observation_delta_indices(self) -> list[int]:
        return list(range(self.sequence_length))

    @property
    def action_delta_indices(self) -> list[int]:
        # Frame-aligned with the observations: action[t] is the command in force when q_t was read.
        return list(range(self.sequence_length))

    @property
    def reward_delta_indices(self) -> None:
        return None
