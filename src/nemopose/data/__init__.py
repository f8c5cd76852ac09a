"""nemopose.data"""
