//! The map's reads: the batched queries (QueryBoxes, QueryPoints, CastRays), each item
//! answered under one read-lock hold after a turn of the query slots, and the map's
//! description. Leaves, files and projections are read in [`super::streams`] and
//! [`super::edits`].

use std::time::Instant;

use canopy_proto::v1 as pb;
use tonic::{Response, Status};

use super::convert::{self, Item};
use super::metrics::Histogram;
use super::server::MapServer;
use super::state::blocking;
use super::status;
use crate::map::{MapError, OccupancyMap};

impl MapServer {
    /// The path every batched query (QueryBoxes, QueryPoints, CastRays) takes: refuses a
    /// batch over the limit, waits for its turn ([`QuerySlots`](super::state::QuerySlots)),
    /// then on the blocking pool validates each item of `field` (`validate`, naming it
    /// `field[i]`), answers them all under one read-lock hold (`answer`) and builds the
    /// response from the answers and the map version they saw (`respond`). The call's time
    /// goes to `latency`.
    pub(super) async fn batched<T, V, A, R>(
        &self,
        field: &'static str,
        items: Vec<T>,
        latency: &Histogram,
        validate: fn(T, Item) -> Result<V, Status>,
        answer: fn(&OccupancyMap, &V) -> Result<A, MapError>,
        respond: fn(Vec<A>, u64) -> R,
    ) -> Result<Response<R>, Status>
    where
        T: Send + 'static,
        V: 'static,
        A: 'static,
        R: Send + 'static,
    {
        let start = Instant::now();
        check_batch(field, items.len(), self.limits.max_batch)?;
        let _turn = self.queries.turn().await?;
        let lock = self.lock.clone();
        let answered = blocking(move || {
            let items = items
                .into_iter()
                .enumerate()
                .map(|(i, item)| validate(item, Item(field, i)))
                .collect::<Result<Vec<_>, _>>()?;
            let shared = lock.read();
            let answers = items
                .iter()
                .enumerate()
                .map(|(i, item)| {
                    answer(&shared.map, item)
                        .map_err(|e| status::engine(&Item(field, i).to_string(), e))
                })
                .collect::<Result<_, Status>>()?;
            Ok(Response::new(respond(answers, shared.version)))
        })
        .await;
        latency.observe(start.elapsed());
        answered
    }

    /// The map's description now (with the replica's place in the log, for a replica).
    /// Its statistics are those last counted ([`super::state::count_statistics`]): constant
    /// time. With `exact`, they are counted now if they are behind the map (a walk of the
    /// tree).
    pub(super) async fn info(&self, exact: bool) -> Result<pb::MapInfo, Status> {
        let server = self.clone();
        blocking(move || {
            let shared = server.lock.read();
            let (at, stats) = match exact {
                true => (shared.version, shared.stats(&server.metrics)),
                false => shared.counted(),
            };
            let mut info = convert::map_info(&stats, at, shared.frames_ingested, shared.version);
            info.replication = server.writer.replica_info(shared.version);
            Ok(info)
        })
        .await
    }
}

/// Refuses a batch over `max` items with `ResourceExhausted` naming the field and limit.
fn check_batch(field: &str, n: usize, max: usize) -> Result<(), Status> {
    if n > max {
        return Err(Status::resource_exhausted(format!(
            "{field}: {n} items exceed the limit of {max} per call (--max-batch)"
        )));
    }
    Ok(())
}
