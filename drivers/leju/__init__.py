"""Leju's hardware node (LejuLab SDK) over CycloneDDS: message types, the project's loopback domain
config, the joint-order map and the joint bus / IMU that drive a real Kuavo through it."""
