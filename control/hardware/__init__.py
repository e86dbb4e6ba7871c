"""Hardware backend: MIT-protocol QDD motors over python-can (DESIGN §6).

``mit`` is the pure codec, ``bus`` the JointDevice over one CAN bus, ``emulator`` the
firmware stand-in that the tests (and the virtual-interface backend) run against.
"""
