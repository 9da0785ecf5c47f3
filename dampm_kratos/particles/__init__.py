"""Particles: the schema, the particle-set container and Algorithm 1 (columns from a DTM and a release)."""
from .particleset import ParticleSet
from .schema import COLUMNS, POINTS3D, SCHEMAS, Field, Schema

__all__ = ["ParticleSet", "COLUMNS", "POINTS3D", "SCHEMAS", "Field", "Schema"]
