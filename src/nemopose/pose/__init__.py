"""nemopose.pose"""
