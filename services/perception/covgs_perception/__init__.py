"""covgs perception: learned geometric-constraint selection (CoVGS-IL).

The learning library lives in :mod:`covgs_perception.learn` and imports no Zenoh; the live
service (``python -m covgs_perception``) sits on top of its inference API.
"""
