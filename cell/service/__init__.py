"""The cell service: PackML-style state machine, job executor, SQLite store and the Zenoh API
for MES and pendant clients. ``cell serve`` runs it; ``cell run-sim`` runs it on the simulated
cell and drives one job end to end through the same API a MES uses.
"""
