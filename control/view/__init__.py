"""The Viser 3D view of the robot and of the policy's proposed actions."""
