"""cam4docc.data"""
