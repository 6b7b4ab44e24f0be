"""Simulator presets: every physical, sensor, operator and task constant of the simulated rig, documented.

A preset is a frozen dataclass; `get_preset("default")` is a clean rig, `get_preset("hard")` a noisier
one (more sensor noise and drift, dropouts, a shakier operator, sloppier placement), `get_preset("varied_grip")`
the default rig with a grasp that squeezes differently from trial to trial. Override single
fields with `dataclasses.replace(get_preset("default"), noise_z_counts=10.0)`. The MuJoCo model's own
constants (pads, friction, stepping) are `tasa_data.sim.mujoco.model.MujocoParams`. Units are SI unless a name says
otherwise (counts are raw uSkin counts).
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, replace


@dataclass(frozen=True)
class SimPreset:
    """All constants of the simulated rig (one place, so a run is described by its preset name + overrides)."""

    name: str = "default"

    # ----- world stepping -----
    dt_s: float = 0.005  # world step (200 Hz): a whole number of MuJoCo physics steps
    command_hz: float = 100.0  # rate at which the teleop loop updates the follower target (held in between)

    # ----- follower: the hand's PD loop (MuJoCo's position servos in the generator and the rollouts) -----
    # tau = kp (q_cmd - q) - kd qdot, saturated at the profile's PWM caps / pwm_per_nm.
    kp_nm_per_rad: float = 1.0  # PD stiffness (an Allegro kp of 1200 PWM/rad at 1200 PWM per N m)
    damping_nms_per_rad: float = 0.06  # the servo's kv (free-motion time constant kv / kp = 60 ms)
    pwm_per_nm: float = 1200.0  # V4 at 12 V: PWM = torque * 1200 (hardware.md); caps the PD torque

    # ----- fingertip geometry and the taxel kernel -----
    capsule_length_m: float = 0.012  # length of the fingertip capsule's axis, ending at the tip centre
    sigma_taxel_m: float = 0.004  # Gaussian spread of a contact load over taxels
    palm_contact: bool = False  # also let the tips touch the palm box (self-touch ground truth)

    # ----- taxel placement on the tip (the profile's 2-D layout mapped onto the sphere + cylinder) -----
    taxel_pitch_m: float = 0.0055  # arc distance between neighbouring taxels on the curved tip
    taxel_patch_center_deg: float = 55.0  # polar angle (from the tip axis toward the pad) of the layout centre

    # ----- uSkin-like sensor -----
    baseline_z_range: tuple[float, float] = (30000.0, 42000.0)  # per-taxel z baseline, uniform (counts)
    baseline_xy_center: float = 32768.0  # x/y rest near mid-scale
    baseline_xy_spread: float = 400.0  # +- uniform spread of the x/y rest value (counts)
    gain_z_counts_per_n: float = 1500.0  # normal load gain (counts per N on a taxel)
    gain_xy_counts_per_n: float = 700.0  # shear gain (counts per N)
    gain_spread: float = 0.15  # per-taxel relative gain spread (uniform +- this fraction)
    noise_z_counts: float = 6.0  # white noise sigma on z
    noise_xy_counts: float = 4.0  # white noise sigma on x, y
    drift_counts_per_sqrt_s: float = 1.5  # baseline random walk (Ornstein-Uhlenbeck) intensity
    drift_tau_s: float = 60.0  # OU relaxation time of the drift
    dropout_rate: float = 0.0  # probability per sample and tip that the whole tip reads 0 (a sensor dropout)
    tactile_hz: float = 100.0  # sensor sample rate (the fake XELA server's rate in the rig)

    # ----- simulated operator -----
    tremor_amp_rad: float = 0.004  # physiological tremor amplitude per joint
    tremor_hz: tuple[float, float] = (7.0, 11.0)  # tremor frequency range
    wander_sigma_rad: float = 0.01  # slow postural wander (OU), stationary sigma
    wander_tau_s: float = 1.5  # OU time constant of the wander
    pinch_share: float = 0.62  # probability that the next segment is a pinch (else free motion or graze)
    graze_share: float = 0.12  # probability of a graze (a pass with barely any contact)
    pinch_poses: int = 24  # size of the operator's repertoire of touching postures per tip pair
    press_depth_m: tuple[float, float] = (0.006, 0.025)  # commanded overshoot beyond touching (PD gives the force)
    hold_s: tuple[float, float] = (0.8, 3.5)  # hold duration of a pinch
    slide_prob: float = 0.5  # share of pinches that slide (rub) along the other tip before release
    free_s: tuple[float, float] = (0.8, 2.5)  # duration of a free-motion segment
    move_s: tuple[float, float] = (0.4, 1.2)  # duration of an approach / release / reposition move
    open_gap_m: float = 0.03  # free poses keep the tip surfaces at least this far apart
    start_open_s: float = 1.0  # each episode starts with the fingers open and still (baseline capture)

    # ----- object tasks: grasp, placement and the expert operator -----
    grip_squeeze_m: float = 0.015  # commanded overshoot of the pinch onto the held object
    # A trial's grasp: its squeeze is grip_squeeze_m x (1 + U(-s, s)) from the episode's "grip" stream, as a person's
    # grip varies from trial to trial (0: every trial of a cell grips alike; the "varied_grip" preset: 0.5).
    grip_squeeze_spread: float = 0.0
    hold_force_n: float = 0.15  # grip normal force of both pads below which the object counts as released
    place_sigma_m: float = 0.0004  # fixture placement jitter per trial (each lateral axis)
    expert_align_s: float = 0.5  # the expert aligns the object on the fixture's axis for this long
    expert_speed_m_s: float = 0.01  # then inserts at this speed along the axis
    expert_gain: float = 0.15  # share of the task-space error corrected per command tick
    expert_damping: float = 1e-5  # damped least squares regulariser (m^2)
    expert_orient_scale_m: float = 0.03  # weight of orientation against position in the expert's error
    dart_sigma_rad: float = 0.003  # DART: stationary sigma of the noise on the executed command, per joint
    dart_tau_s: float = 0.3  # DART: time constant of that noise (Ornstein-Uhlenbeck)

    def to_dict(self) -> dict:
        return asdict(self)


DEFAULT_PRESET = SimPreset()

HARD_PRESET = replace(
    DEFAULT_PRESET,
    name="hard",
    noise_z_counts=14.0,
    noise_xy_counts=9.0,
    drift_counts_per_sqrt_s=5.0,
    gain_spread=0.3,
    dropout_rate=0.003,
    tremor_amp_rad=0.007,
    wander_sigma_rad=0.018,
    place_sigma_m=0.0007,
    dart_sigma_rad=0.006,
)

# The default world, but each trial's grasp squeezes differently (docs/simulation.md, "The grasp from trial to trial").
VARIED_GRIP_PRESET = replace(DEFAULT_PRESET, name="varied_grip", grip_squeeze_spread=0.5)

PRESETS: dict[str, SimPreset] = {"default": DEFAULT_PRESET, "hard": HARD_PRESET, "varied_grip": VARIED_GRIP_PRESET}


def get_preset(preset: str | SimPreset = "default") -> SimPreset:
    """A preset by name ("default", "hard", "varied_grip"), or the given preset unchanged."""
    if isinstance(preset, SimPreset):
        return preset
    try:
        return PRESETS[preset]
    except KeyError:
        raise ValueError(f"unknown simulator preset {preset!r}; known: {', '.join(PRESETS)}") from None
