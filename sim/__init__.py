"""polyhop.sim"""
