"""cam4docc.models"""
