"""3D steps on the points: the ground and the refinement of the stem labels."""
