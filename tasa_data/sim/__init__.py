"""The simulated rig on MuJoCo: the left Allegro from the hand profile, taxels from contacts, object tasks.

One world (`tasa_data.sim.mujoco.MujocoWorld`) for everything: `tasa_data.sim.generate.generate_episode` /
`write_dataset` (batch, no wire; the operator for self-touch, the DART-perturbed expert for object tasks),
`tasa_data.sim.world.World` + `tasa_data.sim.policy_rollout.rollout` (policies in the world),
`tasa_data.sim.rig.SimRig` (the world in torque mode behind the three wire-level fakes). Modules are
imported lazily so `import tasa_data.sim` stays cheap (and does not load MuJoCo).
"""

__all__ = ["SimRig", "World", "generate_episode", "get_preset", "rollout", "write_dataset"]


def __getattr__(name: str):
    if name == "SimRig":
        from tasa_data.sim.rig import SimRig

        return SimRig
    if name == "World":
        from tasa_data.sim.world import World

        return World
    if name == "rollout":
        from tasa_data.sim.policy_rollout import rollout

        return rollout
    if name in ("generate_episode", "write_dataset"):
        from tasa_data.sim import generate

        return getattr(generate, name)
    if name == "get_preset":
        from tasa_data.sim.presets import get_preset

        return get_preset
    raise AttributeError(f"module 'tasa_data.sim' has no attribute {name!r}")
