"""Live recording from a Universal Robots arm (RTDE) and a camera into a session folder."""
