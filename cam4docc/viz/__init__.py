"""cam4docc.viz"""
