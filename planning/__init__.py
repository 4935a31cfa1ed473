"""polyhop.planning"""
