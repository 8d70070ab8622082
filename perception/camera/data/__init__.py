"""Data files shipped with perception.camera (the ORB vocabulary)."""
