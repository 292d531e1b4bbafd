"""cam4docc.instances"""
