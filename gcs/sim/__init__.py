"""The offline simulator: the ground's controller closed around the emulated vehicle's plant.

The only part of :mod:`gcs` that imports :mod:`sitl_vehicle`.
"""
