//! WGS84 geodetic coordinates to a local East-North-Up frame (metres, up = z) about an origin, and back:
//! geodetic → Earth-centred Earth-fixed (ECEF) → ENU, the standard construction (e.g. Hofmann-Wellenhof
//! et al., *GNSS*, 2008, §10.2), with the inverse ECEF → geodetic by Bowring's iteration.

use nalgebra::{Matrix3, Vector3};

/// WGS84 semi-major axis, metres.
const A_M: f64 = 6_378_137.0;
/// WGS84 flattening.
const F: f64 = 1.0 / 298.257_223_563;

/// A WGS84 position: latitude and longitude in degrees, height above the ellipsoid in metres.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Geodetic {
    /// Latitude, degrees (north positive).
    pub latitude_deg: f64,
    /// Longitude, degrees (east positive).
    pub longitude_deg: f64,
    /// Height, metres.
    pub height_m: f64,
}

fn e2() -> f64 {
    F * (2.0 - F)
}

/// ECEF coordinates (metres) of a geodetic position.
pub fn ecef_from_geodetic(g: &Geodetic) -> Vector3<f64> {
    let (lat, lon) = (g.latitude_deg.to_radians(), g.longitude_deg.to_radians());
    let n = A_M / (1.0 - e2() * lat.sin().powi(2)).sqrt();
    Vector3::new(
        (n + g.height_m) * lat.cos() * lon.cos(),
        (n + g.height_m) * lat.cos() * lon.sin(),
        (n * (1.0 - e2()) + g.height_m) * lat.sin(),
    )
}

/// The geodetic position of ECEF coordinates (Bowring's iteration; sub-millimetre near the surface).
pub fn geodetic_from_ecef(p: &Vector3<f64>) -> Geodetic {
    let lon = p.y.atan2(p.x);
    let r = p.x.hypot(p.y);
    let mut lat = p.z.atan2(r * (1.0 - e2()));
    let mut height = 0.0;
    for _ in 0..10 {
        let n = A_M / (1.0 - e2() * lat.sin().powi(2)).sqrt();
        height = r / lat.cos() - n;
        lat = p.z.atan2(r * (1.0 - e2() * n / (n + height)));
    }
    Geodetic {
        latitude_deg: lat.to_degrees(),
        longitude_deg: lon.to_degrees(),
        height_m: height,
    }
}

/// The local East-North-Up frame at `origin`.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct EnuFrame {
    /// The frame's origin.
    pub origin: Geodetic,
    origin_ecef: Vector3<f64>,
    /// Rows: east, north, up, in ECEF.
    enu_from_ecef: Matrix3<f64>,
}

impl EnuFrame {
    /// The ENU frame at `origin`.
    pub fn new(origin: Geodetic) -> Self {
        let (lat, lon) = (
            origin.latitude_deg.to_radians(),
            origin.longitude_deg.to_radians(),
        );
        let (sl, cl, sp, cp) = (lon.sin(), lon.cos(), lat.sin(), lat.cos());
        let enu_from_ecef =
            Matrix3::new(-sl, cl, 0.0, -sp * cl, -sp * sl, cp, cp * cl, cp * sl, sp);
        Self {
            origin,
            origin_ecef: ecef_from_geodetic(&origin),
            enu_from_ecef,
        }
    }

    /// ENU coordinates (metres) of a geodetic position.
    pub fn enu(&self, g: &Geodetic) -> Vector3<f64> {
        self.enu_from_ecef * (ecef_from_geodetic(g) - self.origin_ecef)
    }

    /// The geodetic position of ENU coordinates.
    pub fn geodetic(&self, enu: &Vector3<f64>) -> Geodetic {
        geodetic_from_ecef(&(self.enu_from_ecef.transpose() * enu + self.origin_ecef))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn enu_axes_point_east_north_up_and_round_trip() {
        let origin = Geodetic {
            latitude_deg: 47.3769,
            longitude_deg: 8.5417,
            height_m: 408.0,
        };
        let f = EnuFrame::new(origin);
        assert!(f.enu(&origin).norm() < 1e-6);
        // 0.001 degree north is 111.2 m north at this latitude (the meridian arc), nothing east.
        let north = f.enu(&Geodetic {
            latitude_deg: origin.latitude_deg + 0.001,
            ..origin
        });
        assert!(
            (north.y - 111.2).abs() < 0.1 && north.x.abs() < 1e-6,
            "{north}"
        );
        // East: 0.001 degree of longitude is 111.3 m * cos(latitude).
        let east = f.enu(&Geodetic {
            longitude_deg: origin.longitude_deg + 0.001,
            ..origin
        });
        assert!((east.x - 75.5).abs() < 0.2 && east.y.abs() < 0.01, "{east}");
        let up = f.enu(&Geodetic {
            height_m: origin.height_m + 10.0,
            ..origin
        });
        assert!((up - Vector3::new(0.0, 0.0, 10.0)).norm() < 1e-6);
        let p = Vector3::new(120.5, -340.25, 17.0);
        let back = f.enu(&f.geodetic(&p));
        assert!((back - p).norm() < 1e-6, "{back}");
    }
}
