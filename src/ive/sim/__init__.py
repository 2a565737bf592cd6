"""ive.sim"""
