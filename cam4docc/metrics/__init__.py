"""cam4docc.metrics"""
