"""Vehicle and sensor simulator: Bailey's FastSLAM simulator, ported."""
