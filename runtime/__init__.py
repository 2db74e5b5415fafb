"""GuideWalk-Kuavo: runtime."""
