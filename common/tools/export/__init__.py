"""Exports of a recording for other tools: Foxglove, ROS 2 bags, TUM trajectories (docs/usage.md, "Foxglove, ROS 2 and evo")."""
