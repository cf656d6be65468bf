"""The wearable side: garment layout, wire format, receiver, clock sync, orientation filters, kinematics."""
