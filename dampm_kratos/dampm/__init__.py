"""The depth-averaged MPM (DAMPM) runout solver: one explicit step, the time loop, its outputs."""
