"""GuideWalk-Kuavo: policy."""
