"""The on-device runtime. It never imports torch."""
