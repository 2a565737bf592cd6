"""ive.agent"""
