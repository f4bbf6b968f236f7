"""Flashing bundles to robots: atomic, verified, with rollback."""
