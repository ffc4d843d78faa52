"""Looking at a reconstruction: the two-view Cycles preview, the orbit camera, turntables and the
bitmap font that labels them."""
