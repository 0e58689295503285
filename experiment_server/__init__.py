"""experiment_server"""
