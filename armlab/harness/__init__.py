"""Measuring and load harnesses, kept apart from the product modules: each is a script
(``python -m armlab.harness.NAME``) that drives armlab from outside and prints figures."""
