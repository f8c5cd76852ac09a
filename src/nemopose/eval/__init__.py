"""nemopose.eval"""
