"""ROS 1 / ROS 2 bags: reading and topic discovery (``reader``), stamp pairing (``pairing``), frame
selection (``selection``), the on-disk pair cache (``cache``) and its torch dataset (``dataset``),
and bag writers for tests and demos (``writer``)."""
