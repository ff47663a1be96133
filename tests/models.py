"""Model files of robots unlike the built-in 6R arms, for the tests."""

# a SCARA (R R P R), modified DH, mm and deg: its flange z always points down
SCARA = """name = "scara"
convention = "mdh"
[units]
length = "mm"
angle = "deg"
[[joints]]
name = "j1"
alpha = 0.0
a = 0.0
d = 400.0
theta = 0.0
lower = -160.0
upper = 160.0
[[joints]]
name = "j2"
alpha = 0.0
a = 400.0
d = 0.0
theta = 0.0
lower = -145.0
upper = 145.0
[[joints]]
name = "j3"
type = "prismatic"
alpha = 180.0
a = 250.0
d = 0.0
theta = 0.0
lower = 0.0
upper = 200.0
[[joints]]
name = "j4"
alpha = 0.0
a = 0.0
d = 50.0
theta = 0.0
lower = -360.0
upper = 360.0
"""
