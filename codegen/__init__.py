"""edgeform codegen: scenario -> symbolic controller (CasADi) -> one C function per agent."""

__version__ = "0.1.0"
