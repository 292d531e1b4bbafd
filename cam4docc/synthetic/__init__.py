"""cam4docc.synthetic"""
