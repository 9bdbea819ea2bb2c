"""The real-time flight over MAVLink: client, autopilot profiles, mission, re-attach, fleet.

Runs against any ArduPilot or PX4 vehicle with :mod:`gcs` alone: nothing here
imports :mod:`sitl_vehicle` or :mod:`gcs.sim`.
"""
