"""A virtual-structure formation law for fleetctl: every robot tracks its own slot
m(t) + c_i around the fleet's trajectory (see ``law.py`` and README.md)."""

from virtual_structure.law import VirtualStructure

__all__ = ["VirtualStructure"]
