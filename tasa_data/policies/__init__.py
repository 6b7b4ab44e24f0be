"""TaSA self-touch and motion policies as LeRobot plugin policies, and tasa-train."""
