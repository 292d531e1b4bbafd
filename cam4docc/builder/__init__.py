"""cam4docc.builder"""
