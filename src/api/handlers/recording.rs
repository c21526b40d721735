//! `POST /v1/identify?recording=true`: every impact of a recording, through the door.

#[allow(unused_imports)]
use super::*;

/// The impacts of a recording, in order.
#[derive(Debug, Clone, Serialize, Deserialize, ToSchema)]
pub struct RecordingResponse {
    /// One per impact found (at most 1000), in the order they happened.
    pub impacts: Vec<RecordingImpactResponse>,
    /// Server-side compute time of the whole recording (us).
    pub compute_time_us: f64,
}

/// One impact of a recording: where it is, and its identification or why it has none.
#[derive(Debug, Clone, Serialize, Deserialize, ToSchema)]
pub struct RecordingImpactResponse {
    /// Its place in the recording (0 for the first).
    pub index: usize,
    /// Its onset (s from the recording's first sample): the window's start plus the
    /// identification's `onset_s`; the trigger's time when it was not identified.
    pub onset_s: f64,
    /// The trigger's time (s).
    pub trigger_s: f64,
    /// The window identified starts here, its pre-trigger baseline included (s).
    pub window_start_s: f64,
    /// ... and ends here (s, exclusive).
    pub window_end_s: f64,
    /// When its features were complete: the instant a live stream of the same samples
    /// decides (s).
    pub decided_s: f64,
    /// The identification, as `/v1/identify` answers one (its compute time the recording's
    /// shared out evenly); null when it could not be made.
    pub identification: Option<IdentifyResponse>,
    /// Why it could not be made; null when it was.
    pub error: Option<Problem>,
}

/// What `POST /v1/identify` answers: one identification, or with `recording=true` one per
/// impact.
#[derive(Debug, Clone, Serialize, ToSchema)]
#[serde(untagged)]
pub enum IdentifyAnswer {
    /// One impact.
    Single(Box<IdentifyResponse>),
    /// A recording's impacts.
    Recording(RecordingResponse),
}

/// The recording's identifications on the identification slots, each identified impact
/// recorded (when the record is on and the request does not say `record: false`).
pub async fn identify_recording(
    state: Arc<AppState>,
    headers: HeaderMap,
    body: TraceBody,
) -> Result<Response, ApiError> {
    let TraceBody {
        input,
        resolved:
            Resolved {
                options: opts,
                tags,
                record,
            },
        room: _room,
        recording: _,
    } = body;
    let source =
        super::identification::http_source(&headers, "POST /v1/identify?recording=true", tags);
    let st = state.clone();
    let (result, micros, kept) = state
        .compute(Work::Identify, move || {
            let t0 = std::time::Instant::now();
            let r = st.service.identify_recording(&input, &opts);
            let micros = t0.elapsed().as_secs_f64() * 1e6;
            let impacts = match r {
                Ok(impacts) => impacts,
                Err(e) => return (Err(e), micros, "off"),
            };
            let views = answer(&impacts, micros);
            let kept = match (record, st.service.recording()) {
                (_, false) => "off",
                (false, _) => "skipped",
                (true, true) => {
                    let want = impacts.iter().filter(|i| i.result.is_ok()).count();
                    let got = st.service.record_recording(&source, &opts, impacts, micros);
                    if got == want {
                        "accepted"
                    } else {
                        "dropped"
                    }
                }
            };
            (Ok(views), micros, kept)
        })
        .await?;
    let impacts = result?;
    for i in &impacts {
        if let Some(id) = &i.identification {
            state.metrics.identified(id.identification.method);
        }
    }
    let mut resp = Json(RecordingResponse {
        impacts,
        compute_time_us: micros,
    })
    .into_response();
    resp.headers_mut()
        .insert("x-impact-record", HeaderValue::from_static(kept));
    Ok(resp)
}

/// The door's impacts as the answer renders them.
pub(crate) fn answer(
    impacts: &[crate::service::RecordingImpact],
    micros: f64,
) -> Vec<RecordingImpactResponse> {
    let share = micros / impacts.len().max(1) as f64;
    impacts
        .iter()
        .map(|imp| {
            let v = imp.view::<(), ()>(None, None);
            let (identification, error) = match &imp.result {
                Ok(out) => (
                    Some(IdentifyResponse {
                        identification: out.identification.clone(),
                        compute_time_us: share,
                        valve_strategy: out.valve_strategy.clone(),
                        known: out.known,
                        analysis: out.analysis.clone(),
                    }),
                    None,
                ),
                Err(e) => (None, Some(ApiError::from(e.clone()).problem())),
            };
            RecordingImpactResponse {
                index: v.index,
                onset_s: v.onset_s,
                trigger_s: v.trigger_s,
                window_start_s: v.window_start_s,
                window_end_s: v.window_end_s,
                decided_s: v.decided_s,
                identification,
                error,
            }
        })
        .collect()
}
