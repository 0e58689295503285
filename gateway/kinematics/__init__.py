"""Pure kinematics: poses and the Δp estimate, constant-curvature joints, swerve modules."""
