//! Robot mode (`vla-load --execute-hz HZ`): each session executes its current chunk at
//! the control rate while the next request is in flight, as a robot served over a
//! network does, and asks the server for real-time chunking. The server reports the
//! jump at each switch; guidance off measures the same jump without pulling.

use std::time::{Duration, Instant};

use super::report::Sample;
use super::LoadConfig;
use super::{observation, session_id, SessionJob};
use crate::pb;

/// Where the robot is: the chunk it executes, since when, from which action.
#[derive(Debug, Clone, Copy)]
struct Executing {
    horizon: usize,
    /// When the robot started on action `from` of this chunk.
    since: Instant,
    from: usize,
}

impl Executing {
    /// The action index the robot is on at `now` (the horizon once it ran out).
    fn at(&self, now: Instant, period: Duration) -> usize {
        let done = (now.saturating_duration_since(self.since).as_secs_f64() / period.as_secs_f64())
            .floor() as usize;
        (self.from + done).min(self.horizon)
    }
}

/// One robot's requests: (session index, samples, times it ran out of actions).
pub(super) async fn robot_loop(
    mut job: SessionJob,
    cfg: LoadConfig,
    hz: f64,
) -> (usize, Vec<Sample>, u64) {
    let period = Duration::from_secs_f64(1.0 / hz);
    let mut samples = Vec::new();
    let mut starved = 0u64;
    let mut id = session_id(&cfg, job.index);
    let mut executing: Option<Executing> = None;
    let mut step = 0u64;
    loop {
        if cfg.requests.is_some_and(|n| step >= n) || job.until.is_some_and(|u| Instant::now() >= u)
        {
            break;
        }
        // The next observation goes out once the robot has executed `every` actions of
        // the chunk it is on (the first at once).
        if let Some(e) = executing {
            let every = cfg.replan_every.unwrap_or(e.horizon / 2).max(1);
            let at = e.since + period * every as u32;
            tokio::time::sleep_until(at.into()).await;
        }
        let sent = Instant::now();
        let executed = executing.map(|e| e.at(sent, period) as u32);
        let rtc = pb::RtcRequest {
            executed,
            delay: None,
            horizon: None,
            hz: Some(hz as f32),
            guidance: Some(cfg.rtc_guidance),
        };
        let result = match observation(&mut job, &cfg, step) {
            Err(e) => Err(e),
            Ok(obs) => job.client.act(&id, &obs.rtc(rtc)).await,
        };
        let arrived = Instant::now();
        samples.push(Sample::new(
            job.index,
            sent - job.start,
            arrived - sent,
            &result,
        ));
        step += 1;
        let Ok(r) = result else { continue };
        id.clone_from(&r.session_id);
        // While the call ran the robot kept executing the old chunk; the new one's action
        // i lines up with the old one's action `executed + i`, so it continues from the
        // number of actions done meanwhile.
        let meanwhile = executing.map_or(0, |e| e.at(arrived, period) - e.at(sent, period));
        if executing.is_some_and(|e| e.at(arrived, period) >= e.horizon) {
            starved += 1;
        }
        executing = Some(Executing {
            horizon: r.horizon,
            since: arrived,
            from: meanwhile.min(r.horizon.saturating_sub(1)),
        });
    }
    let _ = job.client.close_session(&id).await;
    (job.index, samples, starved)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_robot_advances_one_action_per_period_and_stops_at_the_horizon() {
        let t0 = Instant::now();
        let e = Executing {
            horizon: 10,
            since: t0,
            from: 3,
        };
        let p = Duration::from_millis(20);
        assert_eq!(e.at(t0, p), 3);
        assert_eq!(e.at(t0 + Duration::from_millis(39), p), 4);
        assert_eq!(e.at(t0 + Duration::from_millis(40), p), 5);
        assert_eq!(e.at(t0 + Duration::from_secs(5), p), 10);
        // A time before `since` (clock order across tasks) is the start, not a panic.
        assert_eq!(e.at(t0 - Duration::from_millis(5), p), 3);
    }
}
