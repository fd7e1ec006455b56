"""Importers of real datasets: each turns a dataset into a recording with a simulated run's input topics."""
