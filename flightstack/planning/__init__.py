"""The actuation-aware planner (the paper's contribution): ``rhno`` (the receding-horizon nullspace
optimisation as a CiLQR problem: the OmniOcta's stage and terminal costs, dynamics and constraints,
compiled) and ``planner`` (the background thread that solves it every 40 ms against the loop's
latest state, hands the plan over, and falls back to MBNO when a solve is late or fails). The
solver itself, which knows nothing of rotors, is ``flightstack.cilqr``.
"""
