"""Plants: the MuJoCo car and the analytic bicycles behind one interface, their registry and calibration."""
