"""PTC (LQ + multirate feedforward), the LuGre DOB, references, and the control law."""
