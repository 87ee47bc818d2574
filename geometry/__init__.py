"""Pure geometry: Sim(3), cameras and rays, alignment."""
