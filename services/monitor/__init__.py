"""Rerun monitor: logs a run to the Rerun viewer or an .rrd file."""
