"""The recorder service: writes the run into a rerun .rrd file."""
