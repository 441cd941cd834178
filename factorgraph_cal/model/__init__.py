"""The cable robot: geometry, inverse and forward kinematics, statics and tensions, measurements."""
