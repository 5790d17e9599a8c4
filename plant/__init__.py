"""The plant: grid files, DC physics, local spaces, and the plant process."""
