"""Evaluation: the standard NOCS protocol, reports and visualisation."""
