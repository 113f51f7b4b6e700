"""Evaluating policies: the 30 Hz chunking runner (sim or robot), sim trials, and the sim↔real reports."""
