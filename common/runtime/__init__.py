"""Running services on the bus: the bus loop, resume from keyframes, the launcher and run_pipeline."""
