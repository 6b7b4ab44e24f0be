"""Simulator presets: every physical, sensor, operator and task constant of the simulated rig, documented.

A preset is a frozen dataclass; `get_preset("default")` is a clean rig, `get_preset("hard")` a noisier
one (more sensor noise and drift, dropouts, a shakier operator, sloppier placement). Override single
fields with `dataclasses.replace(get_preset("default"), mu=0.3)`. Units are SI unless a name says
otherwise (counts are raw uSkin counts).
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, replace


@dataclass(frozen=True)
class SimPreset:
    """All constants of the simulated rig (one place, so a run is described by its preset name + overrides)."""

    name: str = "default"

    # ----- world stepping -----
    dt_s: float = 0.005  # world step (200 Hz): joint settle, contact, objects
    command_hz: float = 100.0  # rate at which the teleop loop updates the follower target (held in between)

    # ----- follower joint dynamics: a compliant PD settle (quasi-static, first order) -----
    # tau_pd = kp (q_cmd - q), saturated at the profile's PWM caps / pwm_per_nm; b qdot = tau_pd + tau_contact.
    kp_nm_per_rad: float = 1.0  # PD stiffness (an Allegro kp of 1200 PWM/rad at 1200 PWM per N m)
    damping_nms_per_rad: float = 0.06  # viscous settle: free-motion time constant b / kp = 60 ms
    pwm_per_nm: float = 1200.0  # V4 at 12 V: PWM = torque * 1200 (hardware.md); caps the PD torque

    # ----- contact (tip capsules, Hertz-like) -----
    capsule_length_m: float = 0.012  # length of the fingertip capsule's axis, ending at the tip centre
    k_hertz: float = 3.0e4  # normal load F = k pen^1.5 (N, pen in m): soft silicone tips, ~2 N at 2 mm
    hunt_crossley_s_per_m: float = 0.5  # contact damping F *= (1 + 1.5 alpha pen_dot), keeps stepping stable
    mu: float = 0.5  # Coulomb friction coefficient tip-tip (shear from relative tangential velocity)
    slip_velocity_mps: float = 0.002  # regularised Coulomb: shear = mu Fn tanh(|v_t| / this)
    sigma_taxel_m: float = 0.004  # Gaussian spread of a contact load over taxels
    palm_contact: bool = False  # also push tips out of the palm box (force only on joints, not on taxels)
    k_palm: float = 3.0e4  # Hertz constant of the tip-palm contact when enabled

    # ----- simulated rig (the world behind the fakes) -----
    # The fake hand holds the contact torque for a whole period, so the rig adds contact as a constraint
    # (motor push into a contact cancelled, approach damped) with the clipped penalty torque on top.
    rig_constraint_damping_nms_per_rad: float = 0.03  # below the fake's inertia / period (2e-4 / 3e-3)
    rig_joint_damping_nms_per_rad: float = 0.02  # the simulated hand's joint damping (its default 0.01 lets a
    # finger that slips off a hard press snap through at >20 rad/s; geared Allegro joints are more damped)
    rig_torque_limit_nm: float = 0.05  # the penalty torque passed to the fake hand is clipped to this per joint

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

    # ----- object tasks: scripted demonstration and physics -----
    grip_squeeze_m: float = 0.015  # commanded overshoot of the pinch onto the held object
    hold_force_n: float = 0.15  # grip normal force below which the object counts as released
    grip_mu: float = 0.6  # tip-object friction: the push the grasp resists is grip_mu * 2 * Fn
    k_block_n_per_m: float = 2000.0  # stiffness of a blocked object against the target's rim
    place_sigma_m: float = 0.0004  # target placement jitter per trial (each lateral axis)
    operator_pos_sigma_m: float = 0.00035  # operator's positioning error per lateral axis
    operator_ang_sigma_deg: float = 1.5  # operator's orientation error at 0 deg
    operator_ang_per_20deg: float = 1.5  # extra orientation error per 20 deg of target angle
    grasp_ang_sigma_deg: float = 1.6  # in-hand angle error of the held object for a 1 mm lead (scales 1/d)
    perceive_frac: float = 0.5  # share of the in-hand error the operator sees and corrects
    lead_break_n: float = 0.9  # rim force that breaks a 1 mm lead (strength scales with d^3)
    chamfer_m: float = 0.0005  # lead-in chamfer of the opening / slot: a small miss can still centre in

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
    operator_pos_sigma_m=0.0005,
    operator_ang_sigma_deg=2.2,
    operator_ang_per_20deg=2.2,
    grasp_ang_sigma_deg=2.2,
    mu=0.7,
)

PRESETS: dict[str, SimPreset] = {"default": DEFAULT_PRESET, "hard": HARD_PRESET}


def get_preset(preset: str | SimPreset = "default") -> SimPreset:
    """A preset by name ("default", "hard"), or the given preset unchanged."""
    if isinstance(preset, SimPreset):
        return preset
    try:
        return PRESETS[preset]
    except KeyError:
        raise ValueError(f"unknown simulator preset {preset!r}; known: {', '.join(PRESETS)}") from None
