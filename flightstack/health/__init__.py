"""The vehicle's health: ``failures`` (knowing of a failed motor, known or detected from the wrench
residual, and the emergency of a failure the vehicle cannot fly with; PX4's failure detector) and
``recovery`` (the feasible-attitude recovery: after a failure, turn to an attitude where hover
still exists instead of falling).
"""
