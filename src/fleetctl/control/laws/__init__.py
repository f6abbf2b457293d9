"""Control laws: the interface every law implements (:mod:`.base`) and the built-in laws."""

from fleetctl.control.laws.base import BROADCAST_FIELDS, Claim, ClaimContext, Law

__all__ = ["BROADCAST_FIELDS", "Claim", "ClaimContext", "Law"]
