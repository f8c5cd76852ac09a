"""nemopose.model"""
