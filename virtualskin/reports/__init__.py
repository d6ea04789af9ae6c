"""Figures, PDF reports and the reproduction of the paper's figures."""
