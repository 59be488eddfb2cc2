"""The reset service: owns each cell's initial-state distribution and reset primitives, and
sequences episode -> tag -> reset -> next episode per cell, escalating to people when a reset fails.

Not yet implemented: issue 7 delivers it.
"""
