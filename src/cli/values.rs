//! Value parsers for flags that more than one subcommand takes.

use std::time::Duration;

use crate::model::sampling::schedule::MidTime;

/// A positive, finite number of seconds.
pub fn positive_secs(s: &str) -> Result<Duration, String> {
    let secs: f64 = s.parse().map_err(|e| format!("`{s}`: {e}"))?;
    if !(secs.is_finite() && secs > 0.0) {
        return Err(format!("`{s}`: needs a positive number of seconds"));
    }
    Duration::try_from_secs_f64(secs).map_err(|e| format!("`{s}`: {e}"))
}

/// A finite number >= 0.
pub fn non_negative_f32(s: &str) -> Result<f32, String> {
    let v: f32 = s.parse().map_err(|e| format!("`{s}`: {e}"))?;
    if !(v.is_finite() && v >= 0.0) {
        return Err(format!("`{s}`: needs a finite number >= 0"));
    }
    Ok(v)
}

/// A time strictly between 0 and 1 (the warm-start sampler's start time).
pub fn open_unit_f32(s: &str) -> Result<f32, String> {
    let t: f32 = s.parse().map_err(|e| format!("`{s}`: {e}"))?;
    if !(t.is_finite() && t > 0.0 && t < 1.0) {
        return Err(format!("`{s}`: needs a number strictly between 0 and 1"));
    }
    Ok(t)
}

/// A two-step mid time, strictly between 0 and 1.
pub fn mid_time(s: &str) -> Result<MidTime, String> {
    let t: f32 = s.parse().map_err(|e| format!("`{s}`: {e}"))?;
    MidTime::new(t).map_err(|e| e.to_string())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn timeouts_take_positive_fractional_seconds() {
        assert_eq!(positive_secs("0.25"), Ok(Duration::from_millis(250)));
        assert_eq!(positive_secs("60"), Ok(Duration::from_secs(60)));
        for bad in ["0", "-1", "nan", "inf", "", "10s", "1e300"] {
            assert!(positive_secs(bad).is_err(), "{bad:?} accepted");
        }
    }

    #[test]
    fn weights_take_finite_non_negative_numbers() {
        assert_eq!(non_negative_f32("0"), Ok(0.0));
        assert_eq!(non_negative_f32("2.5"), Ok(2.5));
        for bad in ["-0.1", "nan", "inf", "", "x"] {
            assert!(non_negative_f32(bad).is_err(), "{bad:?} accepted");
        }
    }

    #[test]
    fn mid_times_lie_strictly_between_zero_and_one() {
        assert_eq!(mid_time("0.5").map(MidTime::time), Ok(0.5));
        for bad in ["0", "1", "-0.3", "nan", "", "x"] {
            assert!(mid_time(bad).is_err(), "{bad:?} accepted");
        }
        assert_eq!(open_unit_f32("0.7"), Ok(0.7));
        for bad in ["0", "1", "1.5", "nan", "inf"] {
            let e = open_unit_f32(bad).unwrap_err();
            assert!(e.contains("strictly between 0 and 1"), "{bad:?}: {e}");
        }
        assert!(open_unit_f32("x").is_err());
    }
}
