"""Experiments built on the house: the paper's furniture experiment (``furniture``)."""
