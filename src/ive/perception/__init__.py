"""ive.perception"""
