"""Koopman EDMD with control: input maps, Lie brackets, lifting dictionaries, fits, model files, evaluation."""
