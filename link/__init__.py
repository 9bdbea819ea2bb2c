"""link package: UDP proxy emulating a slow radio link between ground station and vehicle.

Run it with ``python -m link --help``; the engine is :class:`link.proxy.LinkProxy`.
"""
