"""CANopen CiA 301/402 subset spoken by the drives.

Object dictionary, EDS, frame codecs, bus opening.
"""
