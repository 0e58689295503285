"""unity_bridge"""
