"""tasa-data: tactile teleoperation data on an Allegro hand with XELA fingertips, as LeRobot datasets."""
