"""m3tr.datasets"""
