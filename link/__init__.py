"""link package: UDP proxy emulating a slow radio link between ground station and vehicle.

Run it with ``python -m link --help``; the engine is :class:`link.proxy.LinkProxy`, driven by
the select loop of :class:`link.multi.LinkGroup` (one or several links, ``--links N``).
"""
