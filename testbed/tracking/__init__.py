"""The tracking stage: every tracking experiment (``testbed track``, Table 2, the fidelity and regime studies) is a
``TrackingJob`` run by ``run_job`` (one, with its files and the failure policy) or ``run_jobs`` (many, reused from
the result store where finished)."""
