"""polyhop.deploy"""
