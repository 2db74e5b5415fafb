"""GuideWalk-Kuavo: training."""
