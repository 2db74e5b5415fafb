"""GuideWalk-Kuavo drivers: robot description, wire codecs, hardware I/O behind small interfaces."""
