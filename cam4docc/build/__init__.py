"""cam4docc.build"""
