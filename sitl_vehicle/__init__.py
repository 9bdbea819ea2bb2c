"""sitl_vehicle package."""
