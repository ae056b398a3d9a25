"""ident"""
