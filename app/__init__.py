"""The dispatcher service: wires allocation, control and sim together."""
