"""Control: the tracking controllers (the Koopman LMPC, the bicycle NMPCs), their registry and the closed loop."""
