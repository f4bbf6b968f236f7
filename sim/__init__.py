"""The synthetic vessel: procedural multi-deck ship, rendered panoramas, XHZ layout and MCAP."""
