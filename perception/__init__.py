"""polyhop.perception"""
