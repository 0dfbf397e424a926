"""Plant fidelity: open loop, closed loop, and the report."""
