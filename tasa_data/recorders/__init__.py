"""Recording: teleoperation loop, 10 Hz synchronizer, durable episode writer, tasa-record."""
