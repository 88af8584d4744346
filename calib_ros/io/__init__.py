"""Files in and out: bags, images, camera YAML, sessions, truth, pairing, outputs."""
