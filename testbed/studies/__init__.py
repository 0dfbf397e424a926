"""The studies: what the project reports (Table 2, plant fidelity), built from every stage."""
