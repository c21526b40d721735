//! The maps the service holds: response maps by id, strategy maps by rig.

#[allow(unused_imports)]
use super::*;
impl Service {
    /// The reference rig's strategy map (what `/v1/strategy` interpolates), when one is loaded.
    pub fn strategy_map(&self) -> Option<Arc<StrategyMap>> {
        self.strategy_map_for(&Rig::default())
    }

    /// Number of loaded maps.
    pub fn map_count(&self) -> usize {
        self.maps.read().map(|m| m.len()).unwrap_or(0)
    }

    /// The map `id`, or the default one.
    pub fn map(&self, id: Option<&str>) -> Result<Arc<MapFile>, ServiceError> {
        let maps = self.maps.read().unwrap_or_else(|p| p.into_inner());
        let id = id.unwrap_or(&self.default_map);
        maps.get(id)
            .cloned()
            .ok_or_else(|| ServiceError::UnknownMap {
                id: id.to_string(),
                known: maps.keys().cloned().collect(),
            })
    }

    /// The map `id`; without one, the default map, or when it was built for other dynamics
    /// than `chain`'s (`identify::chain::Chain::dynamics`), a loaded map of the same rig built
    /// for them (the first by id), if any.
    pub fn map_for(
        &self,
        id: Option<&str>,
        chain: &crate::identify::chain::Chain,
    ) -> Result<Arc<MapFile>, ServiceError> {
        let default = self.map(id)?;
        let want = chain.dynamics();
        if id.is_some() || default.chain() == want {
            return Ok(default);
        }
        let maps = self.maps.read().unwrap_or_else(|p| p.into_inner());
        let best = maps
            .values()
            .filter(|m| m.rig == default.rig && m.chain() == want)
            .min_by(|a, b| a.id.cmp(&b.id))
            .cloned();
        Ok(best.unwrap_or(default))
    }

    /// Summaries of every loaded map, by id.
    pub fn list_maps(&self) -> Vec<MapInfo> {
        let maps = self.maps.read().unwrap_or_else(|p| p.into_inner());
        maps.values().map(|m| map_info(m)).collect()
    }

    /// Adds a strategy map (or replaces the one with the same id).
    pub fn upsert_strategy_map(&self, sm: StrategyMap) {
        let mut v = self.strategies.write().unwrap_or_else(|e| e.into_inner());
        v.retain(|m| m.id != sm.id);
        v.push(Arc::new(sm));
    }

    /// Unloads the strategy map `id`, unless it is the last one made for its rig (an
    /// identification on that rig keeps a recommendation); whether it was unloaded.
    pub fn remove_strategy_map(&self, id: &str) -> bool {
        let mut v = self.strategies.write().unwrap_or_else(|e| e.into_inner());
        let Some(i) = v.iter().position(|m| m.id == id) else {
            return false;
        };
        let rig = v[i].rig;
        if v.iter()
            .filter(|m| same_rig_but_charge(&m.rig, &rig))
            .count()
            < 2
        {
            return false;
        }
        v.remove(i);
        true
    }

    /// Every loaded strategy map.
    pub fn strategy_maps(&self) -> Vec<Arc<StrategyMap>> {
        self.strategies
            .read()
            .unwrap_or_else(|e| e.into_inner())
            .clone()
    }

    /// The strategy map made for `rig` (any charge) with the default options, else any made
    /// for it, when one is loaded.
    pub fn strategy_map_for(&self, rig: &Rig) -> Option<Arc<StrategyMap>> {
        let v = self.strategies.read().unwrap_or_else(|e| e.into_inner());
        let of_rig = || v.iter().filter(|m| same_rig_but_charge(&m.rig, rig));
        of_rig()
            .find(|m| m.options == StrategyOptions::default())
            .or_else(|| of_rig().next())
            .cloned()
    }

    /// The strategy map for an identification on `rig` decided `decision_s` after contact: of
    /// the maps made for the rig with the default options but for the decision instant, the
    /// one whose valve acts nearest the decision (a tie goes to the later map), else any map of
    /// the rig. An earlier map's valve acts at the decision instead (the valve cannot act on a
    /// decision not yet made), a little later than that map assumed: a decision at 3.5 ms acts
    /// with the 3 ms map from 3.5 ms rather than idling until the 5 ms map's instant.
    pub fn strategy_map_at(&self, rig: &Rig, decision_s: f64) -> Option<Arc<StrategyMap>> {
        let v = self.strategies.read().unwrap_or_else(|e| e.into_inner());
        let default = StrategyOptions::default();
        let t = |m: &&Arc<StrategyMap>| m.options.decision_time_s;
        let timed: Vec<&Arc<StrategyMap>> = v
            .iter()
            .filter(|m| {
                same_rig_but_charge(&m.rig, rig)
                    && StrategyOptions {
                        decision_time_s: default.decision_time_s,
                        ..m.options
                    } == default
            })
            .collect();
        // Distances in microseconds, so that a tie is exact and goes to the later map.
        let key = |m: &&&Arc<StrategyMap>| {
            let us = ((t(m) - decision_s).abs() * 1e6).round() as i64;
            (us, std::cmp::Reverse((t(m) * 1e6).round() as i64))
        };
        timed
            .iter()
            .min_by_key(key)
            .map(|m| Arc::clone(m))
            .or_else(|| v.iter().find(|m| same_rig_but_charge(&m.rig, rig)).cloned())
    }

    /// Loads `map`, replacing a loaded map of the same id (a map file that changed); refuses a
    /// new id when the service holds its maximum.
    pub fn upsert_map(&self, map: MapFile) -> Result<(), ServiceError> {
        let mut maps = self.maps.write().unwrap_or_else(|p| p.into_inner());
        if !maps.contains_key(&map.id) && maps.len() >= self.limits.max_maps {
            return Err(ServiceError::Conflict(format!(
                "the server holds its maximum of {} maps",
                self.limits.max_maps
            )));
        }
        maps.insert(map.id.clone(), Arc::new(map));
        Ok(())
    }

    /// Unloads map `id`; whether it was loaded.
    pub fn remove_map(&self, id: &str) -> bool {
        let mut maps = self.maps.write().unwrap_or_else(|p| p.into_inner());
        maps.remove(id).is_some()
    }

    /// Loads a built map; refuses an id in use or a full service.
    pub fn insert_map(&self, map: MapFile) -> Result<MapInfo, ServiceError> {
        let mut maps = self.maps.write().unwrap_or_else(|p| p.into_inner());
        if maps.contains_key(&map.id) {
            return Err(ServiceError::Conflict(format!(
                "a map {:?} is already loaded",
                map.id
            )));
        }
        if maps.len() >= self.limits.max_maps {
            return Err(ServiceError::Conflict(format!(
                "the server holds its maximum of {} maps",
                self.limits.max_maps
            )));
        }
        let info = map_info(&map);
        maps.insert(map.id.clone(), Arc::new(map));
        Ok(info)
    }
}
