"""The browser viewer (viser): the live map, trajectory, panels and controls."""
