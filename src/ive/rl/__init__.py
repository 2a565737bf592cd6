"""ive.rl"""
