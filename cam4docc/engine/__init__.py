"""cam4docc.engine"""
