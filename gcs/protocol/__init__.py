"""Protocol facts shared by the ground station and the emulated vehicle: endpoints, mode encodings, signing."""
