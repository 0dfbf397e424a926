"""Realism: what a real car's loop adds between plant and controller: sensors, latency, timing, disturbances, EKF."""
