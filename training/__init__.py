"""Training the bundled demo network on synthetic scenes."""
