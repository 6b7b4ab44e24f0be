"""The rig as LeRobot plugins: the Allegro + XELA follower (a Robot) and the Dynamixel leader (a Teleoperator)."""
