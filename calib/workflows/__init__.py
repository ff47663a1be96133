"""What each command does, on loaded inputs: identify, design, iso, compensate, export (one module each).

The CLI parses options and calls these; the notebooks and the public API (:mod:`calib`) call them too.
"""
