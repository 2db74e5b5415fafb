"""GuideWalk-Kuavo: perception."""
