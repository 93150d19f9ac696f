"""Offline analysis of a vehicle, apart from the flight-time packages: ``capability`` (which wrenches
and hover attitudes stay feasible with failed motors, an LP survey; ``python -m sitl capability``).
The feasible-attitude recovery reads its survey.
"""
