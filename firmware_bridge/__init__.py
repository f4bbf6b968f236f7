"""The serial wire protocol, its Python codec, the portable C decoder and MAVLink output."""
