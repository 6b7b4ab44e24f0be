"""Device drivers (Dynamixel leader, Allegro hand, XELA stream), each with one transport seam; no recording logic."""
