"""nemopose.engine"""
