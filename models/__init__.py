"""Shipped model files (data package). See the .md beside each model for licence and provenance."""

from pathlib import Path

MODELS_DIR = Path(__file__).resolve().parent
