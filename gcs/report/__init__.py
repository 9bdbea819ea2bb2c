"""Outputs: tracking metrics, summary and time-series files, figures."""
