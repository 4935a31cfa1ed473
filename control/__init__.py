"""polyhop.control"""
