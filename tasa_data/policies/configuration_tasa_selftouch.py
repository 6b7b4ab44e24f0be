"""Configuration of the TaSA self-touch FCN (phase 1, paper Table I) as a lerobot plugin policy.

Every size comes from the hand profile named by `handedness`, `active_fingers` and `taxel_rows`: inputs
[q_t, q_cmd] (2 x n_joints), outputs [s_hat (n_tactile), auxiliary target (n_joints)].
"""

from __future__ import annotations

from dataclasses import dataclass, field

from lerobot.configs.policies import PreTrainedConfig
from lerobot.configs.types import NormalizationMode
from lerobot.optim.optimizers import AdamConfig

from tasa_data.hand import DEFAULT_PROFILE, HandProfile

STATE_KEY = "observation.state"
TACTILE_KEY = "observation.tactile"
ACTION_KEY = "action"
PAIRINGS = ("prev", "same")
AUX_TARGETS = ("state", "command", "none")


def _default_minmax() -> dict[str, NormalizationMode]:
    # MIN_MAX maps each dimension to [-1, 1]; the policy shifts targets to [0, 1] for its final GELU.
    return {"STATE": NormalizationMode.MIN_MAX, "ACTION": NormalizationMode.MIN_MAX}


def check_minmax(mapping: dict[str, NormalizationMode], policy: str) -> None:
    for key in ("STATE", "ACTION"):
        mode = NormalizationMode(mapping.get(key, NormalizationMode.IDENTITY))
        if mode is not NormalizationMode.MIN_MAX:
            raise ValueError(
                f"{policy}: normalization_mapping[{key!r}] is {mode.value}; the TaSA policies need MIN_MAX "
                "(their scaling buffers and the [0, 1] GELU targets assume it)"
            )


@dataclass
class HandFields:
    """The hand profile as plain config fields (JSON in config.json); `profile` rebuilds it."""

    handedness: str = DEFAULT_PROFILE.handedness
    active_fingers: list[str] = field(default_factory=lambda: list(DEFAULT_PROFILE.active_fingers))
    taxel_rows: list[int] = field(default_factory=lambda: list(DEFAULT_PROFILE.taxel_rows))

    @property
    def profile(self) -> HandProfile:
        return HandProfile(
            handedness=self.handedness,  # type: ignore[arg-type]
            active_fingers=tuple(self.active_fingers),
            taxel_rows=tuple(self.taxel_rows),
        )

    def set_profile(self, profile: HandProfile) -> None:
        self.handedness = profile.handedness
        self.active_fingers = list(profile.active_fingers)
        self.taxel_rows = list(profile.taxel_rows)

    def check_features(self, policy: str) -> None:
        """The dataset's feature shapes must match the profile; says which flag to change when not."""
        p = self.profile
        expected = {STATE_KEY: p.n_joints, TACTILE_KEY: p.n_tactile, ACTION_KEY: p.n_joints}
        feats = {**(self.input_features or {}), **(self.output_features or {})}  # type: ignore[attr-defined]
        if not feats:
            return
        for key, dim in expected.items():
            if key not in feats:
                raise ValueError(f"{policy}: the dataset has no {key!r} feature (the TaSA dataset contract needs it)")
            got = int(feats[key].shape[-1])
            if got != dim:
                raise ValueError(
                    f"{policy}: dataset {key} has {got} values but the hand profile (active_fingers="
                    f"{list(p.active_fingers)}, taxel_rows={list(p.taxel_rows)}) gives {dim}: pass "
                    "--policy.active_fingers / --policy.taxel_rows matching the dataset"
                )


@PreTrainedConfig.register_subclass("tasa_selftouch")
@dataclass
class TasaSelftouchConfig(HandFields, PreTrainedConfig):
    """The self-touch FCN: Linear(2n->64) GELU Dropout, Linear(64->128) GELU | Dropout, Linear(128->64) GELU,
    Linear(64->n_tactile+n) GELU (Table I), trained by MSE on min-max normalised targets.
    """

    # Hidden widths of the encoder (each followed by GELU and dropout) and the decoder (GELU, no dropout).
    encoder_dims: list[int] = field(default_factory=lambda: [64, 128])
    decoder_dims: list[int] = field(default_factory=lambda: [64])
    dropout: float = 0.2
    # Which recorded command is paired with q_t (docs/training.md, "Command pairing"). Frame t holds q_t, T_t
    # and action[t], the target the PD loop was tracking when q_t and T_t were read. "prev" = action[t]: the
    # previous command (the paper's q^des_{t-1}, emitted before the measurement, in force at the tick).
    # "same" = action[t+1]: the command emitted at tick t from that tick's observation (the paper's table's
    # q^cmd_t); an episode's last frame pairs with its own action[t] (lerobot pads by repetition).
    # Checkpoints written before this definition with pairing="prev" paired action[t-1].
    pairing: str = "prev"
    # The auxiliary output (n_joints): "state" reconstructs q_t, "command" the paired command, "none" = no loss.
    aux_target: str = "state"
    aux_loss_weight: float = 1.0
    tactile_loss_weight: float = 1.0
    normalization_mapping: dict[str, NormalizationMode] = field(default_factory=_default_minmax)
    # Adam as in the paper (lr 1e-3); lerobot-train also clips gradients at grad_clip_norm.
    optimizer_lr: float = 1e-3
    optimizer_grad_clip_norm: float = 10.0

    def __post_init__(self) -> None:
        super().__post_init__()
        if self.pairing not in PAIRINGS:
            raise ValueError(f"tasa_selftouch: pairing {self.pairing!r} must be one of {PAIRINGS}")
        if self.aux_target not in AUX_TARGETS:
            raise ValueError(f"tasa_selftouch: aux_target {self.aux_target!r} must be one of {AUX_TARGETS}")
        if not 0.0 <= self.dropout < 1.0:
            raise ValueError(f"tasa_selftouch: dropout {self.dropout} must be in [0, 1)")
        if not self.encoder_dims or any(d <= 0 for d in [*self.encoder_dims, *self.decoder_dims]):
            raise ValueError("tasa_selftouch: encoder_dims must be non-empty and all widths positive")
        self.profile  # noqa: B018  (validates the hand fields early)
        check_minmax(self.normalization_mapping, "tasa_selftouch")

    @property
    def input_dim(self) -> int:
        return self.profile.selftouch_input_dim

    @property
    def output_dim(self) -> int:
        return self.profile.selftouch_output_dim

    def get_optimizer_preset(self) -> AdamConfig:
        return AdamConfig(lr=self.optimizer_lr, grad_clip_norm=self.optimizer_grad_clip_norm)

    def get_scheduler_preset(self) -> None:
        return None

    def validate_features(self) -> None:
        self.check_features("tasa_selftouch")

    @property
    def observation_delta_indices(self) -> None:
        return None

    @property
    def action_delta_indices(self) -> list[int] | None:
        # prev reads the frame's own action (no multi-frame lookup: stock lerobot-train goes as fast as on a
        # single-frame dataset); same hands the policy (B, 2, n_joints) = [action[t], action[t+1]].
        return [0, 1] if self.pairing == "same" else None

    @property
    def reward_delta_indices(self) -> None:
        return None
