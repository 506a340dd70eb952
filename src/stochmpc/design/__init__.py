"""Offline design (thesis Chapter 3): immutable, inspectable, saveable designs."""

from .certificates import theorem1_certificate
from .psmpc import PSMPCDesign, design_psmpc

__all__ = ["PSMPCDesign", "design_psmpc", "theorem1_certificate"]
