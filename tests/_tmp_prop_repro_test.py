import numpy as np
from hypothesis import given, reproduce_failure, settings, strategies as st
from test_properties import cases, _coef
from qp_cases import make_case, reference

@reproduce_failure('6.173.3', b'AXicFYrJDQAgEAIXb6NNTf81GcXAAwZIFMQkictwCZrBogTVYdPEIVu+SF43ndC3SfY3Ho98CiE=')
@settings(database=None)
@given(case=cases(slack=False), shifts=st.lists(_coef, min_size=1, max_size=4))
def test_x(case, shifts):
    batch = [case] + [
        make_case(case.A, case.c + d * (1 + np.abs(case.c)), case.k, case.P, case.lo, case.hi)
        for d in shifts
    ]
    print("A=", case.A.tolist(), "c=", [b.c.tolist() for b in batch], "k=", case.k.tolist(), "P=", case.P.tolist(), case.lo.tolist(), case.hi.tolist())
    assert False
