"""task_sets"""
