"""Evaluation: test metrics of frozen policies on the crossroad, reports and figures."""
