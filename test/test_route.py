"""Route CSV parsing, grade from elevation (smoothed, unknown = flat), speed limits."""
from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from busenergy_ros.core.route import Route, RouteError


def write(tmp_path: Path, rows: list[str]) -> Path:
    path = tmp_path / 'route.csv'
    path.write_text('s_m,elevation_m,speed_limit_mps,stop_dwell_s\n' + '\n'.join(rows) + '\n')
    return path


def test_constant_slope_and_flat_unknown(tmp_path: Path) -> None:
    rows = [f'{s},{0.03 * s:.3f},13.89,0' for s in range(0, 1001, 50)]
    rows += [f'{s},,13.89,0' for s in range(1050, 2001, 50)]
    route = Route.from_csv(write(tmp_path, rows), grade_smoothing_m=40.0)
    assert route.length_m == 2000.0
    # Well inside the known stretch the grade is the slope; in the unknown part it is 0.
    assert route.grade_scalar(500.0) == pytest.approx(0.03, rel=1e-9)
    np.testing.assert_allclose(route.grade_at([200.0, 700.0]), 0.03, rtol=1e-9)
    assert route.grade_scalar(1500.0) == 0.0
    assert route.grade_scalar(-5.0) == 0.0 and route.grade_scalar(5000.0) == 0.0
    s = np.linspace(-10, 2010, 777)
    np.testing.assert_allclose(route.grade_at(s), [route.grade_scalar(x) for x in s.tolist()],
                               rtol=1e-13, atol=1e-15)
    # Every position on the route (the whole-trip path without masks): the same numbers as
    # the scalar path, bit for bit, grid points included.
    on = np.concatenate((np.linspace(0.0, 1999.9, 501), np.arange(0.0, 1995.0, 5.0)))
    np.testing.assert_array_equal(route.grade_at(on), [route.grade_scalar(x) for x in on.tolist()])


def test_smoothing_spreads_a_step(tmp_path: Path) -> None:
    rows = ['0,10,13.89,0', '500,10,13.89,0', '505,12,13.89,0', '1000,12,13.89,0']
    route = Route.from_csv(write(tmp_path, rows), grade_smoothing_m=40.0)
    peak = route.grade_at(np.arange(450, 560, 1.0)).max()
    assert peak == pytest.approx(2.0 / 45.0, rel=0.15)  # 2 m spread over ~45 m
    _, elev = route.elevation_profile()
    assert elev[-1] == pytest.approx(2.0, abs=0.05)


def test_speed_limits_and_stops(tmp_path: Path) -> None:
    rows = ['0,,8.33,0', '300,,13.89,20', '900,,19.44,0', '1200,,13.89,30']
    route = Route.from_csv(write(tmp_path, rows))
    np.testing.assert_allclose(route.speed_limit_at([0, 299, 300, 950, 1200]),
                               [8.33, 8.33, 13.89, 19.44, 19.44])
    s, dwell = route.stops
    assert s.tolist() == [300.0, 1200.0] and dwell.tolist() == [20.0, 30.0]


def test_reversed_is_the_other_direction(tmp_path: Path) -> None:
    rows = ['0,100,8.33,0', '300,103,13.89,20', '900,109,19.44,0', '1200,112,13.89,30']
    route = Route.from_csv(write(tmp_path, rows))
    back = route.reversed()
    assert back.s_m.tolist() == [0.0, 300.0, 900.0, 1200.0]
    # Each stretch keeps its limit: 900-1200 m (19.44) is 0-300 m driven back, and so on.
    np.testing.assert_allclose(back.speed_limit_at([0.0, 299.0, 300.0, 899.0, 1000.0]),
                               [19.44, 19.44, 13.89, 13.89, 8.33])
    s, dwell = back.stops
    assert s.tolist() == [0.0, 900.0] and dwell.tolist() == [30.0, 20.0]
    # Uphill one way (1 %) is downhill the other, at the mirrored position.
    assert back.grade_scalar(150.0) == pytest.approx(-route.grade_scalar(1050.0), rel=1e-9)
    assert route.grade_scalar(1050.0) == pytest.approx(0.01, rel=1e-6)
    assert back.source.endswith('(reversed)')
    twice = back.reversed()
    for name in ('s_m', 'elevation_m', 'stop_dwell_s'):
        np.testing.assert_array_equal(getattr(twice, name), getattr(route, name))
    np.testing.assert_array_equal(twice.speed_limit_mps[:-1], route.speed_limit_mps[:-1])
    learned = Route(route.s_m, route.elevation_m, route.speed_limit_mps, route.stop_dwell_s,
                    extra={'learned_speed_mps': np.full(4, 9.0)})
    with pytest.raises(RouteError, match='learned columns .learned_speed_mps.'):
        learned.reversed()


@pytest.mark.parametrize(('rows', 'pattern'), [
    (['5,,10,0', '10,,10,0'], 'first row must be s_m = 0'),
    (['0,,10,0', '100,,10,0', '50,,10,0'], 's_m must increase'),
    (['0,,10,0', '100,abc,10,0'], "line 3: elevation_m 'abc'"),
    (['0,,0,0', '100,,10,0'], 'speed_limit_mps must be > 0'),
    (['0,,10,0'], 'at least two rows'),
    (['0,,10', '100,,10,0'], 'expected 4 fields'),
])
def test_bad_route_files(tmp_path: Path, rows: list[str], pattern: str) -> None:
    with pytest.raises(RouteError, match=pattern):
        Route.from_csv(write(tmp_path, rows))


def test_bad_header_and_missing(tmp_path: Path) -> None:
    path = tmp_path / 'r.csv'
    path.write_text('s,elev\n0,1\n')
    with pytest.raises(RouteError, match='header must be'):
        Route.from_csv(path)
    with pytest.raises(RouteError, match='cannot read'):
        Route.from_csv(tmp_path / 'none.csv')


def test_a_grade_steeper_than_any_road_is_refused(tmp_path: Path) -> None:
    """A 3 % slope with its elevations in millimetres (x 1000, what hypothesis's scaled column
    was) is a 3000 % grade: refused by the route loader, naming the file and the grade, instead
    of a bag blamed later for an energy 0.09 times the predicted."""
    rows = [f'{s},{30.0 * s:.3f},13.89,0' for s in range(0, 251, 25)]
    with pytest.raises(RouteError, match=r'route .*route\.csv: grade 30 at s_m = \d+ .*'
                                         r'steeper than any road \(\|grade\| <= 0\.5\)'):
        Route.from_csv(write(tmp_path, rows))
    # Downhill as well; the bound is on the smoothed grade, which the model uses.
    with pytest.raises(RouteError, match='grade -30 at'):
        Route.from_csv(write(tmp_path, [f'{s},{7500 - 30.0 * s:.3f},13.89,0'
                                        for s in range(0, 251, 25)]))
    # Routes built in code too (a reversed or learned route goes through the same check).
    with pytest.raises(RouteError, match='^route: grade'):
        Route(np.array([0.0, 100.0]), np.array([0.0, 80.0]), np.array([10.0, 10.0]),
              np.zeros(2))
    # The steepest street (37 %) is a road; an 8 m height-map step is spread by the smoothing
    # (and refused without it, with the parameter named).
    steep = Route.from_csv(write(tmp_path, [f'{s},{0.37 * s:.3f},5,0'
                                            for s in range(0, 501, 50)]))
    assert steep.grade_scalar(250.0) == pytest.approx(0.37)
    step = ['0,10,13.89,0', '500,10,13.89,0', '501,18,13.89,0', '1000,18,13.89,0']
    assert Route.from_csv(write(tmp_path, step), grade_smoothing_m=40.0).grade_grid.max() < 0.2
    with pytest.raises(RouteError, match='route.grade_smoothing_m = 0 m'):
        Route.from_csv(write(tmp_path, step), grade_smoothing_m=0.0)
