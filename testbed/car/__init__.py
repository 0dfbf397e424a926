"""The car: its published figures, the MJCF model and its variants, and the rig that reads and drives it."""
