"""CANopen CiA 301/402 subset spoken by the drives: object dictionary, EDS, frame codecs, bus opening."""
