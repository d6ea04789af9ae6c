"""Robot descriptions and what derives from them: Pinocchio model, MuJoCo world, conventions, geometry."""
