"""Shared vocabulary of every layer: the error types, JSON that stays finite, atomic files.

Imports nothing else of hil (docs/architecture.md, "Layers").
"""
