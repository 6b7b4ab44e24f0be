"""The simulated rig: index-thumb kinematics, contact to taxels, a simulated operator, object tasks."""
