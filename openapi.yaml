openapi: 3.1.0
info:
  title: boneset
  version: 0.1.0
  summary: Reconstruction of complex proximal humerus fractures from their fracture lines.
  description: |
    Upload a case (a fractured bone: fragments with meshes and annotated fracture lines, see
    `case-format.md`), create a job, follow its progress (polling or Server-Sent Events),
    then read the result document and a binary glTF scene per ranked solution.

    Every error is an RFC 9457 problem document (`application/problem+json`) with a stable
    `type` of the form `urn:boneset:problem:<slug>`. In production mode every `/v1` call
    needs `Authorization: Bearer <API key>`; a tenant sees only its own cases and jobs
    (another tenant's are `404`).
  license:
    name: MIT OR Apache-2.0
    identifier: MIT OR Apache-2.0
servers:
  - url: http://127.0.0.1:8080
    description: development mode (loopback only)
# Production mode requires the bearer key; development mode runs without keys.
security:
  - bearer: []
  - {}
tags:
  - name: cases
  - name: jobs
  - name: artefacts
  - name: operations
paths:
  /v1/cases:
    get:
      tags: [cases]
      operationId: listCases
      summary: The caller's cases, newest first
      description: |
        The tenant's cases, newest first (by creation time, then id), in pages of
        `page_size`; each item is a summary (fragments, labels) so a list view needs this one
        request. `next_page_token` fetches the next page (with the same filters); it is
        `null` on the last page. Pages are stable while cases are uploaded: a new case is
        newer than every listed one, so no case comes twice and none is skipped. Unknown query
        parameters are refused (`422`), so a misspelt filter never lists everything.
      parameters:
        - $ref: '#/components/parameters/PageSize'
        - $ref: '#/components/parameters/CasePageToken'
        - $ref: '#/components/parameters/LabelFilter'
        - $ref: '#/components/parameters/CreatedAfter'
        - $ref: '#/components/parameters/CreatedBefore'
      responses:
        '200':
          description: A page of cases.
          content:
            application/json:
              schema: { $ref: '#/components/schemas/CaseList' }
        '400': { $ref: '#/components/responses/Problem' }
        '401': { $ref: '#/components/responses/Unauthorized' }
        '422': { $ref: '#/components/responses/Problem' }
        '503': { $ref: '#/components/responses/Busy' }
        default: { $ref: '#/components/responses/Problem' }
    post:
      tags: [cases]
      operationId: uploadCase
      summary: Upload a case
      description: |
        Multipart form: a part `manifest` holding `case.json`, and one part per mesh named by
        its file name (as the manifest's `mesh` fields name it). STL (binary or ASCII), PLY
        (ASCII or binary) and OBJ. The whole case is validated before anything is stored; a
        rejected upload leaves nothing behind and is answered with a problem document naming
        the `fault`, the `fragment` and the `part`.

        `fracture_lines` is optional per fragment: a fragment uploaded without the key gets
        its lines found by the engine on its mesh (see `getCaseFractureLines`); given lines
        are always used as given. An explicit empty list is refused (`no_fracture_lines`).

        A case may instead be one labelled volume (a segmentation): `case.json` names it in
        `volume` and each fragment gives its `label` (the voxel value, 1-65535) and optionally
        its `id` and `role`, no `mesh`; without `fragments` every label is a fragment. The
        volume is one more part, named by its file name: NIfTI-1 (`.nii`, `.nii.gz`), NRRD
        (`.nrrd`, `.seg.nrrd`; raw, gzip or ASCII encoding) or a DICOM Segmentation (`.dcm`,
        SEG, BINARY or FRACTIONAL, uncompressed; a label is a segment number). A volume sent
        ALONE, without a `manifest` part, is a case too: every label (every segment) a
        fragment. At most 512 x 512 x 1000 voxels by default (`limit_exceeded`, checked on
        the header). Each label becomes a closed surface at the volume's resolution (surface
        nets, smoothed within one voxel), in the volume's WORLD coordinates, which are then
        the frame of the reconstruction's transforms (stated in the result's `frame`): for
        NIfTI the sform (else the qform) frame, RAS+ (x to the patient's right, y anterior, z
        superior; a file with neither is taken in its voxel axes, in mm); for NRRD its `space
        directions` and `space origin` in its `space` (3D Slicer writes LPS+, DICOM patient
        coordinates); for a SEG DICOM patient coordinates (LPS+) of its Frame of Reference,
        each frame placed by its Image Position (Patient). Ids and roles missing from
        case.json come from Slicer's segment names (`SegmentN_Name`) or the SEG's Segment
        Labels (a role when the name says `shaft`, `head`, `greater` or `lesser`), else the
        id is `label-<value>`. A SEG's Study Instance UID, Frame of Reference UID, patient
        and accession attributes and study date become the case's `study` (fields case.json
        gives win), so the DICOM export and the STOW-RS push land in the CT's study. A SEG
        whose segment skips slices (`volume_fault: missing_frames`), with segments that
        share voxels (`overlapping_segments`), frames off one slice grid or compressed pixel
        data (`unsupported`) is refused. A label without voxels
        (`empty_label`), of a few voxels of noise (`noise_label`), whose surface is mostly the
        volume's border (`label_at_edge`) or made of two large separate parts
        (`split_label`) is refused with `fragment`, `label` and `part` (the volume) named.
        `GET /v1/cases/{id}/fragments/{fragment}/mesh.stl` returns each extracted surface.

        FROM THE ARCHIVE: with `Content-Type: application/json` and `{"dicomweb":
        {"study_instance_uid": ..., "series_instance_uid": ...}}` (optionally `labels`) the
        service retrieves that series by WADO-RS from the tenant's configured archive (the
        endpoint of the STOW-RS push, `wado_url` else `stow_url` in BONESET_DICOMWEB_FILE,
        with its credentials) and makes its one SEG instance the case, as if it had been
        uploaded alone (stored as `segmentation.dcm`). The answer comes once the series is
        retrieved and the case stored: nothing is stored before, so a retrieval cut off (the
        archive, the network, a restart of the service) leaves no case and the request
        fails; repeat it. `404` when the archive has no such series, `422` (`fault`
        `no_segmentation`, `several_segmentations`; type `no-archive` for a tenant without
        an archive), `502` when the archive is unreachable (`archive-unavailable`, with
        `Retry-After`) or refuses (`archive-refused`: credentials, not multipart DICOM).
      requestBody:
        required: true
        content:
          multipart/form-data:
            schema:
              type: object
              properties:
                manifest:
                  # A JSON document (encoding below), not any bytes: the full rules are the
                  # README's case format; this says what a schema can.
                  type: object
                  required: [format, fragments]
                  properties:
                    format: { type: string, enum: [boneset-case/1] }
                    units: { type: string, enum: [mm] }
                    fragments: { type: array, minItems: 1, items: { type: object } }
                  description: |
                    case.json (`boneset-case/1`); required unless the upload is one labelled
                    volume alone. It may carry an optional `study` object, the
                    DICOM identifiers of the CT the meshes were segmented from (schema
                    `StudyContext`): the DICOM export then goes into a new series of that study.
                    They are stored with the case, deleted with it, returned only to its tenant
                    (inside its DICOM exports) and never logged.
                labels:
                  $ref: '#/components/schemas/Labels'
              # Part names are plain mesh or volume file names (boneset_io::check_part_name);
              # others are refused with 422 `bad_part_name`, control characters with 400.
              propertyNames:
                pattern: '^(manifest|labels|[A-Za-z0-9_][A-Za-z0-9_ .-]{0,250}[.]([Ss][Tt][Ll]|[Pp][Ll][Yy]|[Oo][Bb][Jj]|[Nn][Ii][Ii]|[Nn][Ii][Ii][.][Gg][Zz]|[Nn][Rr][Rr][Dd]|[Dd][Cc][Mm]))$'
              additionalProperties:
                type: string
                format: binary
                description: A mesh or the labelled volume, the part named by its file name.
            encoding:
              manifest:
                contentType: application/json
              labels:
                contentType: application/json
          application/json:
            schema: { $ref: '#/components/schemas/CaseFromArchive' }
      responses:
        '201':
          description: The case was stored.
          headers:
            Location:
              schema: { type: string }
          content:
            application/json:
              schema: { $ref: '#/components/schemas/Case' }
          links:
            GetCase:
              operationId: getCase
              parameters: { id: '$response.body#/id' }
            DeleteCase:
              operationId: deleteCase
              parameters: { id: '$response.body#/id' }
            CreateJob:
              operationId: createJob
              requestBody: { case_id: '$response.body#/id' }
        '400': { $ref: '#/components/responses/Problem' }
        '401': { $ref: '#/components/responses/Unauthorized' }
        '413': { $ref: '#/components/responses/Problem' }
        '404': { $ref: '#/components/responses/Problem' }
        '415': { $ref: '#/components/responses/Problem' }
        '422': { $ref: '#/components/responses/InvalidCase' }
        '502': { $ref: '#/components/responses/Problem' }
        '503': { $ref: '#/components/responses/Busy' }
        '507': { $ref: '#/components/responses/Full' }
        default: { $ref: '#/components/responses/Problem' }
  /v1/cases/{id}:
    parameters:
      - $ref: '#/components/parameters/CaseId'
    get:
      tags: [cases]
      operationId: getCase
      summary: A case
      responses:
        '200':
          description: The case.
          content:
            application/json:
              schema: { $ref: '#/components/schemas/Case' }
        '401': { $ref: '#/components/responses/Unauthorized' }
        '404': { $ref: '#/components/responses/Problem' }
        default: { $ref: '#/components/responses/Problem' }
    delete:
      tags: [cases]
      operationId: deleteCase
      summary: Delete a case, its files and its finished jobs
      responses:
        '204': { description: Deleted. }
        '401': { $ref: '#/components/responses/Unauthorized' }
        '404': { $ref: '#/components/responses/Problem' }
        '409': { $ref: '#/components/responses/Problem' }
        default: { $ref: '#/components/responses/Problem' }
  /v1/cases/{id}/fracture-lines:
    parameters:
      - $ref: '#/components/parameters/CaseId'
    get:
      tags: [cases]
      operationId: getCaseFractureLines
      summary: Every fragment's fracture lines, given or found on its mesh
      description: |
        Per fragment, in upload order: the lines given in case.json (`source: given`), or
        those the engine finds on the mesh of a fragment uploaded without any (`source:
        extracted`, each with a `confidence`, and the `mesh_kind` they were found on), or, when
        none can be found on it, an `error` saying why (a job of this case then fails naming
        the fragment). Points are in the fragment's uploaded coordinates, so a viewer draws
        them on the uploaded mesh; a client corrects them and uploads a new case with them as
        `fracture_lines`. These are the lines a job of the case uses. Found on each request (a
        few hundred milliseconds for a case of real CT meshes).
      parameters:
        - $ref: '#/components/parameters/IfNoneMatch'
      responses:
        '200':
          description: The lines.
          headers:
            ETag: { schema: { type: string } }
          content:
            application/json:
              schema: { $ref: '#/components/schemas/LinesDocument' }
        '304': { description: Not modified. }
        '401': { $ref: '#/components/responses/Unauthorized' }
        '404': { $ref: '#/components/responses/Problem' }
        default: { $ref: '#/components/responses/Problem' }
  /v1/cases/{id}/fragments/{fragment}/mesh.stl:
    parameters:
      - $ref: '#/components/parameters/CaseId'
      - $ref: '#/components/parameters/CaseFragment'
    get:
      tags: [cases]
      operationId: getCaseFragmentStl
      summary: One fragment's surface as the engine reads it, binary STL
      description: |
        The fragment's mesh in the case's own coordinates: the uploaded mesh as read, or, for
        a volume case, the surface extracted from its label, in the volume's world frame (see
        `uploadCase`), so a client sees exactly what was reconstructed. Streamed;
        `Content-Length` is exact.
      parameters:
        - $ref: '#/components/parameters/IfNoneMatch'
      responses:
        '200':
          description: The fragment's surface.
          headers:
            ETag: { schema: { type: string } }
            Content-Disposition:
              description: '`attachment; filename="<case>-<fragment>.stl"`'
              schema: { type: string }
          content:
            model/stl:
              schema: { type: string, format: binary }
        '304': { description: Not modified. }
        '401': { $ref: '#/components/responses/Unauthorized' }
        '404': { $ref: '#/components/responses/Problem' }
        default: { $ref: '#/components/responses/Problem' }
  /v1/jobs:
    get:
      tags: [jobs]
      operationId: listJobs
      summary: The caller's jobs, newest first
      description: |
        The tenant's jobs, newest first (by creation time, then id), in pages of `page_size`,
        filtered by status, case, labels and creation time. Each item is a summary: status,
        progress, times, labels and, for a succeeded job, its best (first-ranked) solution's
        rank, frem and number of warnings, so a list view needs this one request.
        `next_page_token` fetches the next page (with the same filters); it is `null` on the
        last page. Pages are stable while jobs are created. Unknown query parameters are
        refused (`422`).
      parameters:
        - $ref: '#/components/parameters/PageSize'
        - $ref: '#/components/parameters/JobPageToken'
        - $ref: '#/components/parameters/LabelFilter'
        - $ref: '#/components/parameters/CreatedAfter'
        - $ref: '#/components/parameters/CreatedBefore'
        - name: status
          in: query
          required: false
          description: Only jobs in one of these statuses (repeat the parameter for several).
          style: form
          explode: true
          schema:
            type: array
            maxItems: 5
            items: { type: string, enum: [queued, running, succeeded, failed, canceled] }
        - name: case_id
          in: query
          required: false
          description: Only the jobs of this case (a case id; any other string is `422`).
          schema: { type: string, pattern: '^case_[0-9a-f]{32}$' }
      responses:
        '200':
          description: A page of jobs.
          content:
            application/json:
              schema: { $ref: '#/components/schemas/JobList' }
        '400': { $ref: '#/components/responses/Problem' }
        '401': { $ref: '#/components/responses/Unauthorized' }
        '422': { $ref: '#/components/responses/Problem' }
        '503': { $ref: '#/components/responses/Busy' }
        default: { $ref: '#/components/responses/Problem' }
    post:
      tags: [jobs]
      operationId: createJob
      summary: Queue a reconstruction of a case
      parameters:
        - name: Idempotency-Key
          in: header
          required: false
          description: The same key with the same body replays the original answer; with another body it is `422`.
          schema: { type: string, minLength: 1, maxLength: 255, pattern: '^[\x21-\x7e]+$' }
      requestBody:
        required: true
        content:
          application/json:
            schema: { $ref: '#/components/schemas/CreateJob' }
      responses:
        '202':
          description: The job was queued (or replayed for a repeated Idempotency-Key).
          headers:
            Location:
              schema: { type: string }
            Retry-After:
              schema: { type: integer }
          content:
            application/json:
              schema: { $ref: '#/components/schemas/Job' }
          links:
            GetJob:
              operationId: getJob
              parameters: { id: '$response.body#/id' }
            CancelJob:
              operationId: cancelJob
              parameters: { id: '$response.body#/id' }
            JobEvents:
              operationId: jobEvents
              parameters: { id: '$response.body#/id' }
            GetResult:
              operationId: getResult
              parameters: { id: '$response.body#/id' }
        '400': { $ref: '#/components/responses/Problem' }
        '401': { $ref: '#/components/responses/Unauthorized' }
        '413': { $ref: '#/components/responses/Problem' }
        '404':
          description: No case of the caller's with this `case_id` (problem `not-found`, `field` `case_id`).
          content:
            application/problem+json:
              schema: { $ref: '#/components/schemas/Problem' }
        '415': { $ref: '#/components/responses/Problem' }
        '422': { $ref: '#/components/responses/Problem' }
        '429': { $ref: '#/components/responses/Busy' }
        '503': { $ref: '#/components/responses/Busy' }
        '507': { $ref: '#/components/responses/Full' }
        default: { $ref: '#/components/responses/Problem' }
  /v1/jobs/{id}:
    parameters:
      - $ref: '#/components/parameters/JobId'
    get:
      tags: [jobs]
      operationId: getJob
      summary: A job, with its progress
      responses:
        '200':
          description: The job; `Retry-After` while it has not finished.
          headers:
            Retry-After:
              schema: { type: integer }
          content:
            application/json:
              schema: { $ref: '#/components/schemas/Job' }
        '401': { $ref: '#/components/responses/Unauthorized' }
        '404': { $ref: '#/components/responses/Problem' }
        default: { $ref: '#/components/responses/Problem' }
    delete:
      tags: [jobs]
      operationId: deleteJob
      summary: Delete a finished job and its result
      responses:
        '204': { description: Deleted. }
        '401': { $ref: '#/components/responses/Unauthorized' }
        '404': { $ref: '#/components/responses/Problem' }
        '409': { $ref: '#/components/responses/Problem' }
        default: { $ref: '#/components/responses/Problem' }
  /v1/jobs/{id}/cancel:
    parameters:
      - $ref: '#/components/parameters/JobId'
    post:
      tags: [jobs]
      operationId: cancelJob
      summary: Cancel a queued or running job
      description: A queued job is canceled at once; a running one stops at the engine's next checkpoint.
      responses:
        '202':
          description: Canceled, or asked to stop.
          content:
            application/json:
              schema: { $ref: '#/components/schemas/Job' }
        '401': { $ref: '#/components/responses/Unauthorized' }
        '404': { $ref: '#/components/responses/Problem' }
        '409': { $ref: '#/components/responses/Problem' }
        default: { $ref: '#/components/responses/Problem' }
  /v1/jobs/{id}/dicom-push:
    parameters:
      - $ref: '#/components/parameters/JobId'
    post:
      tags: [jobs]
      operationId: requeueDicomPush
      summary: Push a succeeded job's best solution to the tenant's DICOMweb archive (again)
      description: |
        Idempotent; no request body. A push that `failed` (the archive refused it, or every
        attempt failed) is queued again: `pending`, `attempts` back to 0, the first attempt at
        once, then the usual retries (the archive's last `answer` and `last_attempt_at` stay
        until the next attempt replaces them). Concurrent calls, on any replica, reset it
        once. A push still `pending` is left as it is; a `delivered` one is never sent again
        (`200`). A job without a push (created with `"dicom_push": false`, or before the
        tenant had an archive) gets one. The body is the push's state, the job's
        `dicom_delivery`; follow it at `GET /v1/jobs/{id}`.
      responses:
        '200':
          description: Already delivered; nothing is sent again.
          content:
            application/json:
              schema: { $ref: '#/components/schemas/DicomDelivery' }
        '202':
          description: Queued (again, or still); `Location` is the job, whose `dicom_delivery` shows the outcome.
          headers:
            Location:
              schema: { type: string }
            Retry-After:
              schema: { type: integer }
          content:
            application/json:
              schema: { $ref: '#/components/schemas/DicomDelivery' }
        '401': { $ref: '#/components/responses/Unauthorized' }
        '404': { $ref: '#/components/responses/Problem' }
        '409':
          description: The job has not succeeded, so there is no solution to push (`urn:boneset:problem:job-not-finished` with `Retry-After` while queued or running, `urn:boneset:problem:job-has-no-result` when it failed or was canceled).
          content:
            application/problem+json:
              schema: { $ref: '#/components/schemas/Problem' }
        '422':
          description: A push would be queued but the tenant has no DICOMweb archive configured (`urn:boneset:problem:dicomweb-not-configured`); the operator adds one in `BONESET_DICOMWEB_FILE`.
          content:
            application/problem+json:
              schema: { $ref: '#/components/schemas/Problem' }
        default: { $ref: '#/components/responses/Problem' }
  /v1/jobs/{id}/events:
    parameters:
      - $ref: '#/components/parameters/JobId'
    get:
      tags: [jobs]
      operationId: jobEvents
      summary: Progress as Server-Sent Events
      description: |
        `event: snapshot` (data: the job) first, then one `event: progress` per engine step
        (data: `{status, done, total, stage, progress}`), then one `event: terminal` (data:
        the finished job), then the stream ends. Event ids number the steps; reconnect with
        `Last-Event-ID` to get the steps missed since, after a fresh snapshot.
      parameters:
        - name: Last-Event-ID
          in: header
          required: false
          schema: { type: string }
      responses:
        '200':
          description: The event stream.
          content:
            text/event-stream:
              schema:
                type: object
                description: One event; `data` is the JSON text of the job or of a progress step.
                properties:
                  event: { type: string, enum: [snapshot, progress, terminal] }
                  data: { type: string }
                  id: { type: string }
        '401': { $ref: '#/components/responses/Unauthorized' }
        '404': { $ref: '#/components/responses/Problem' }
        default: { $ref: '#/components/responses/Problem' }
  /v1/jobs/{id}/result:
    parameters:
      - $ref: '#/components/parameters/JobId'
    get:
      tags: [artefacts]
      operationId: getResult
      summary: The result document of a succeeded job
      parameters:
        - $ref: '#/components/parameters/IfNoneMatch'
      responses:
        '200':
          description: "The result document (`boneset-result/1`) with a strong ETag; it changes only when an adjustment is saved as a new solution, so it is served with `Cache-Control: private, no-cache`."
          headers:
            ETag:
              schema: { type: string }
          content:
            application/json:
              schema: { $ref: '#/components/schemas/Result' }
        '304': { description: Not modified. }
        '401': { $ref: '#/components/responses/Unauthorized' }
        '404': { $ref: '#/components/responses/Problem' }
        '409': { $ref: '#/components/responses/Problem' }
        default: { $ref: '#/components/responses/Problem' }
  /v1/jobs/{id}/solutions/{rank}/scene.glb:
    parameters:
      - $ref: '#/components/parameters/JobId'
      - name: rank
        in: path
        required: true
        description: 1-based rank of the solution.
        schema: { type: string }
    get:
      tags: [artefacts]
      operationId: getScene
      summary: Binary glTF scene of one solution
      description: |
        A root node scales millimetres to metres; under it one node per reconstructed
        fragment with its mesh and the solution's transform (`matrix`), a distinct colour per
        fragment, and its fracture lines as line primitives. Excluded fragments are left out.
      parameters:
        - $ref: '#/components/parameters/IfNoneMatch'
      responses:
        '200':
          description: The scene, immutable, with a strong ETag.
          headers:
            ETag:
              schema: { type: string }
          content:
            model/gltf-binary:
              schema: { type: string, format: binary }
        '304': { description: Not modified. }
        '401': { $ref: '#/components/responses/Unauthorized' }
        '404': { $ref: '#/components/responses/Problem' }
        '409': { $ref: '#/components/responses/Problem' }
        default: { $ref: '#/components/responses/Problem' }
  /v1/jobs/{id}/solutions/{rank}/model.stl:
    parameters:
      - $ref: '#/components/parameters/JobId'
      - $ref: '#/components/parameters/Rank'
    get:
      tags: [artefacts]
      operationId: getModelStl
      summary: The whole reduced model of one solution, binary STL
      description: |
        Every fragment of the solution moved into its reconstructed pose (the reference
        fragment's upload frame, millimetres), as one binary STL (`f32`) for 3D printing.
        Streamed; `Content-Length` is exact. Immutable, with a strong ETag.
      parameters:
        - $ref: '#/components/parameters/IfNoneMatch'
      responses:
        '200':
          description: The model.
          headers:
            ETag: { schema: { type: string } }
            Content-Disposition:
              description: '`attachment; filename="<job>-solution-<rank>-model.stl"`'
              schema: { type: string }
          content:
            model/stl:
              schema: { type: string, format: binary }
        '304': { description: Not modified. }
        '401': { $ref: '#/components/responses/Unauthorized' }
        '404': { $ref: '#/components/responses/Problem' }
        '409': { $ref: '#/components/responses/Problem' }
        default: { $ref: '#/components/responses/Problem' }
  /v1/jobs/{id}/solutions/{rank}/model.ply:
    parameters:
      - $ref: '#/components/parameters/JobId'
      - $ref: '#/components/parameters/Rank'
    get:
      tags: [artefacts]
      operationId: getModelPly
      summary: The whole reduced model of one solution, binary PLY
      description: As `model.stl`, as one binary little-endian PLY (`float` vertices, `int` indices), streamed.
      parameters:
        - $ref: '#/components/parameters/IfNoneMatch'
      responses:
        '200':
          description: The model.
          headers:
            ETag: { schema: { type: string } }
            Content-Disposition:
              description: '`attachment; filename="<job>-solution-<rank>-model.ply"`'
              schema: { type: string }
          content:
            application/octet-stream:
              schema: { type: string, format: binary }
        '304': { description: Not modified. }
        '401': { $ref: '#/components/responses/Unauthorized' }
        '404': { $ref: '#/components/responses/Problem' }
        '409': { $ref: '#/components/responses/Problem' }
        default: { $ref: '#/components/responses/Problem' }
  /v1/jobs/{id}/solutions/{rank}/fragments/{fragment}/mesh.stl:
    parameters:
      - $ref: '#/components/parameters/JobId'
      - $ref: '#/components/parameters/Rank'
      - $ref: '#/components/parameters/Fragment'
    get:
      tags: [artefacts]
      operationId: getFragmentStl
      summary: One fragment's mesh in its reconstructed pose, binary STL
      description: The fragment as uploaded, moved by the solution's transform. Streamed; `Content-Length` is exact.
      parameters:
        - $ref: '#/components/parameters/IfNoneMatch'
      responses:
        '200':
          description: The fragment.
          headers:
            ETag: { schema: { type: string } }
            Content-Disposition:
              description: '`attachment; filename="<job>-solution-<rank>-<fragment>.stl"`'
              schema: { type: string }
          content:
            model/stl:
              schema: { type: string, format: binary }
        '304': { description: Not modified. }
        '401': { $ref: '#/components/responses/Unauthorized' }
        '404': { $ref: '#/components/responses/Problem' }
        '409': { $ref: '#/components/responses/Problem' }
        default: { $ref: '#/components/responses/Problem' }
  /v1/jobs/{id}/solutions/{rank}/fragments/{fragment}/mesh.ply:
    parameters:
      - $ref: '#/components/parameters/JobId'
      - $ref: '#/components/parameters/Rank'
      - $ref: '#/components/parameters/Fragment'
    get:
      tags: [artefacts]
      operationId: getFragmentPly
      summary: One fragment's mesh in its reconstructed pose, binary PLY
      parameters:
        - $ref: '#/components/parameters/IfNoneMatch'
      responses:
        '200':
          description: The fragment.
          headers:
            ETag: { schema: { type: string } }
            Content-Disposition:
              description: '`attachment; filename="<job>-solution-<rank>-<fragment>.ply"`'
              schema: { type: string }
          content:
            application/octet-stream:
              schema: { type: string, format: binary }
        '304': { description: Not modified. }
        '401': { $ref: '#/components/responses/Unauthorized' }
        '404': { $ref: '#/components/responses/Problem' }
        '409': { $ref: '#/components/responses/Problem' }
        default: { $ref: '#/components/responses/Problem' }
  /v1/jobs/{id}/solutions/{rank}/measures:
    parameters:
      - $ref: '#/components/parameters/JobId'
      - $ref: '#/components/parameters/Rank'
    get:
      tags: [artefacts]
      operationId: getMeasures
      summary: Clinical measures of one solution
      description: |
        Read off the reconstructed geometry (definitions in docs/integrating.md): head-shaft angle,
        head retroversion (only when the shaft fragment reaches the elbow), the head's height
        above the greater tuberosity (only when a fragment has role `greater_tuberosity`), and
        each fragment's displacement from its uploaded (fractured) position. A measure that is
        not defined has `value: null` and says why.
      parameters:
        - $ref: '#/components/parameters/IfNoneMatch'
      responses:
        '200':
          description: The measures, immutable, with a strong ETag.
          headers:
            ETag: { schema: { type: string } }
          content:
            application/json:
              schema: { $ref: '#/components/schemas/Measures' }
        '304': { description: Not modified. }
        '401': { $ref: '#/components/responses/Unauthorized' }
        '404': { $ref: '#/components/responses/Problem' }
        '409': { $ref: '#/components/responses/Problem' }
        '422': { $ref: '#/components/responses/Problem' }
        default: { $ref: '#/components/responses/Problem' }
  /v1/jobs/{id}/solutions/{rank}/adjust:
    parameters:
      - $ref: '#/components/parameters/JobId'
      - $ref: '#/components/parameters/Rank'
    post:
      tags: [artefacts]
      operationId: adjustSolution
      summary: Adjust a solution by hand and refine it over its contacts
      description: |
        The surgeon's interactive adjustment: the fragments in `transforms` start from the given
        transforms instead of the solution's, the fragments in `locked` (and always the
        reference fragment) stay where they are, and every other fragment is refined over all
        contacts. Answers the refined transforms, frem, every contact's length and residuals,
        each fragment's uncertainty and the clinical measures. With `save: true` the
        adjustment becomes a new solution of the job (ranked after the last one, with its
        `origin`), served by every per-solution endpoint and in the result document;
        otherwise nothing is stored.
      requestBody:
        required: true
        content:
          application/json:
            schema: { $ref: '#/components/schemas/AdjustRequest' }
      responses:
        '200':
          description: The adjustment (saved or not).
          content:
            application/json:
              schema: { $ref: '#/components/schemas/Adjustment' }
        '400': { $ref: '#/components/responses/Problem' }
        '401': { $ref: '#/components/responses/Unauthorized' }
        '404': { $ref: '#/components/responses/Problem' }
        '409': { $ref: '#/components/responses/Problem' }
        '415': { $ref: '#/components/responses/Problem' }
        '422': { $ref: '#/components/responses/Problem' }
        '503': { $ref: '#/components/responses/Busy' }
        default: { $ref: '#/components/responses/Problem' }
  /v1/jobs/{id}/solutions/{rank}/dicom:
    parameters:
      - $ref: '#/components/parameters/JobId'
      - name: rank
        in: path
        required: true
        description: 1-based rank of the solution.
        schema: { type: string }
    get:
      tags: [artefacts]
      operationId: getDicom
      summary: The solution as DICOM (Encapsulated STL, one instance per fragment)
      description: |
        One DICOM Encapsulated STL instance (SOP Class 1.2.840.10008.5.1.4.1.1.104.3, modality
        `M3D`, Manufacturing 3D Model module in mm) per reconstructed fragment, its mesh moved
        into its reduced pose, in the coordinates of the uploaded meshes (the CT's) and, when
        the case gave one, the CT's Frame of Reference UID. The instances form a new series
        (Series Description: rank, frem and warnings) in the case's study (`study` in the
        manifest), or in a new study with a generated UID and empty patient attributes. The
        Content Label and Document Title name the fragment. UIDs are derived from the job, so
        the export is the same every time. `multipart/related; type="application/dicom"` (the
        DICOMweb convention, the default) or, with `Accept: application/zip`, a zip of
        `<fragment>.dcm` files.
      parameters:
        - $ref: '#/components/parameters/IfNoneMatch'
      responses:
        '200':
          description: The instances, immutable, with a strong ETag.
          headers:
            ETag:
              schema: { type: string }
          content:
            multipart/related:
              schema: { type: string, format: binary }
            application/zip:
              schema: { type: string, format: binary }
        '304': { description: Not modified. }
        '401': { $ref: '#/components/responses/Unauthorized' }
        '404': { $ref: '#/components/responses/Problem' }
        '406': { $ref: '#/components/responses/Problem' }
        '409': { $ref: '#/components/responses/Problem' }
        default: { $ref: '#/components/responses/Problem' }
  /healthz:
    get:
      tags: [operations]
      operationId: healthz
      summary: Liveness
      security: []
      responses:
        '200':
          description: Alive.
          content:
            application/json:
              schema: { $ref: '#/components/schemas/Status' }
  /readyz:
    get:
      tags: [operations]
      operationId: readyz
      summary: Readiness (store reachable, not shutting down)
      security: []
      responses:
        '200':
          description: Ready.
          content:
            application/json:
              schema: { $ref: '#/components/schemas/Status' }
        '503': { $ref: '#/components/responses/Busy' }
  /metrics:
    get:
      tags: [operations]
      operationId: metrics
      summary: Prometheus metrics
      security: []
      responses:
        '200':
          description: Text exposition format.
          content:
            text/plain:
              schema: { type: string }
        default: { $ref: '#/components/responses/Problem' }
  /openapi.yaml:
    get:
      tags: [operations]
      operationId: openapi
      summary: This document
      security: []
      responses:
        '200':
          description: OpenAPI 3.1.
          content:
            application/yaml: {}
components:
  securitySchemes:
    bearer:
      type: http
      scheme: bearer
      description: An API key bound to a tenant (production mode).
  parameters:
    CaseId:
      name: id
      in: path
      required: true
      description: A case id, as `POST /v1/cases` returned it.
      schema: { type: string, pattern: '^case_[0-9a-f]{32}$' }
    JobId:
      name: id
      in: path
      required: true
      description: A job id, as `POST /v1/jobs` returned it.
      schema: { type: string, pattern: '^job_[0-9a-f]{32}$' }
    Rank:
      name: rank
      in: path
      required: true
      description: 1-based rank of the solution.
      schema: { type: string }
    Fragment:
      name: fragment
      in: path
      required: true
      description: A fragment id of the solution.
      schema: { type: string }
    CaseFragment:
      name: fragment
      in: path
      required: true
      description: A fragment id of the case.
      schema: { type: string }
    PageSize:
      name: page_size
      in: query
      required: false
      description: Items per page.
      schema: { type: integer, minimum: 1, maximum: 100, default: 20 }
    CasePageToken:
      name: page_token
      in: query
      required: false
      description: |
        The `next_page_token` of the previous page: the position of its last case (its
        creation time in ms and its id). The next page is the cases strictly after it under
        this request's filters (any token of this form is a position; another tenant's token
        is only a position in your own listing). Any other string is `422` (field
        `page_token`).
      schema: { type: string, pattern: '^(0|[1-9][0-9]{0,15})-case_[0-9a-f]{32}$' }
    JobPageToken:
      name: page_token
      in: query
      required: false
      description: |
        The `next_page_token` of the previous page: the position of its last job (its
        creation time in ms and its id). The next page is the jobs strictly after it under
        this request's filters. Any other string is `422` (field `page_token`).
      schema: { type: string, pattern: '^(0|[1-9][0-9]{0,15})-job_[0-9a-f]{32}$' }
    LabelFilter:
      name: label
      in: query
      required: false
      description: |
        `key:value` (split at the first `:`): only items with that label. Repeat it for
        several; all must match.
      style: form
      explode: true
      schema:
        type: array
        maxItems: 16
        items: { type: string, pattern: '^[a-z0-9._/-]{1,63}:[^\x00-\x1f\x7f-\x9f]{0,255}$' }
    CreatedAfter:
      name: created_after
      in: query
      required: false
      description: Only items created at or after this RFC 3339 time (encode a `+` offset as `%2B`).
      schema: { type: string, format: date-time }
    CreatedBefore:
      name: created_before
      in: query
      required: false
      description: Only items created before this RFC 3339 time.
      schema: { type: string, format: date-time }
    IfNoneMatch:
      name: If-None-Match
      in: header
      required: false
      schema: { type: string }
  responses:
    Problem:
      description: A problem document.
      content:
        application/problem+json:
          schema: { $ref: '#/components/schemas/Problem' }
    Unauthorized:
      description: Missing or unknown API key.
      headers:
        WWW-Authenticate:
          schema: { type: string }
      content:
        application/problem+json:
          schema: { $ref: '#/components/schemas/Problem' }
    InvalidCase:
      description: The case is not valid (`urn:boneset:problem:invalid-case`), or a limit is exceeded.
      content:
        application/problem+json:
          schema: { $ref: '#/components/schemas/CaseProblem' }
    Busy:
      description: Over a bound; retry after `Retry-After` seconds.
      headers:
        Retry-After:
          schema: { type: integer }
      content:
        application/problem+json:
          schema: { $ref: '#/components/schemas/Problem' }
    Full:
      description: The storage is full (`urn:boneset:problem:insufficient-storage`); nothing was stored. Retry after `Retry-After` seconds.
      headers:
        Retry-After:
          schema: { type: integer }
      content:
        application/problem+json:
          schema: { $ref: '#/components/schemas/Problem' }
  schemas:
    Problem:
      type: object
      description: RFC 9457 problem document.
      required: [type, title, status, detail]
      properties:
        type: { type: string, description: 'urn:boneset:problem:<slug>' }
        title: { type: string }
        status: { type: integer }
        detail: { type: string }
        field: { type: string, description: The request field at fault. }
        limit: {}
      additionalProperties: true
    CaseProblem:
      allOf:
        - $ref: '#/components/schemas/Problem'
        - type: object
          properties:
            fault: { type: string, description: 'Stable code of the fault (e.g. `missing_mesh`, `bad_mesh`, `non_finite`, `too_few_points`).' }
            fragment: { type: string }
            part: { type: string, description: 'The multipart part (mesh or volume file name, or `manifest`).' }
            path: { type: string, description: JSON path in case.json. }
            mesh_fault: { type: string }
            volume_fault: { type: string, description: 'Refines `bad_volume`: `unknown_format`, `truncated`, `malformed`, `unsupported`, `bad_affine`, `bad_label_value`, `no_labels`, `missing_frames`, `overlapping_segments`, `limit_exceeded`.' }
            label: { type: integer, description: 'The voxel value at fault (`empty_label`, `noise_label`, `label_at_edge`, `split_label`, `duplicate_label`).' }
    Status:
      type: object
      required: [status]
      properties:
        status: { type: string }
    Case:
      type: object
      required: [id, created_at, fragments, parameters, files, links]
      properties:
        id: { type: string }
        created_at: { type: string, format: date-time }
        fragments: { type: array, items: { type: string } }
        parameters: { type: object }
        files:
          type: array
          items:
            type: object
            required: [name, size, sha256]
            properties:
              name: { type: string }
              size: { type: integer }
              sha256: { type: string }
        labels: { $ref: '#/components/schemas/Labels' }
        links: { type: object }
    Labels:
      type: object
      description: |
        Client labels: key/value strings set when the case is uploaded (the multipart part
        `labels`, a JSON object) or the job created (the field `labels`), returned in the
        documents and filterable (`label=key:value`). At most 16; a key is 1-63 characters of
        `a-z`, `0-9`, `.`, `_`, `-` and `/`; a value at most 255 characters, no control
        characters. Anything else is `422` (field `labels`) saying what to fix.
      maxProperties: 16
      propertyNames: { pattern: '^[a-z0-9._/-]{1,63}$' }
      additionalProperties: { type: string, maxLength: 255, pattern: '^[^\x00-\x1f\x7f-\x9f]*$' }
    CaseSummary:
      type: object
      required: [id, created_at, fragments, fragment_count, labels, links]
      properties:
        id: { type: string }
        created_at: { type: string, format: date-time }
        fragments: { type: array, items: { type: string }, description: Fragment ids in manifest order. }
        fragment_count: { type: integer, minimum: 0 }
        labels: { $ref: '#/components/schemas/Labels' }
        links:
          type: object
          description: '`self` (the case), `jobs` (its jobs: `GET /v1/jobs?case_id=`).'
    CaseList:
      type: object
      required: [items, next_page_token]
      properties:
        items: { type: array, items: { $ref: '#/components/schemas/CaseSummary' } }
        next_page_token: { type: [string, 'null'], description: The next page's `page_token`; `null` on the last page. }
    BestSolution:
      type: object
      description: The best (first-ranked) solution of a succeeded job.
      required: [rank, frem, warnings]
      properties:
        rank: { type: integer, minimum: 1 }
        frem: { type: [number, 'null'], description: Its frem, mm. }
        warnings: { type: integer, minimum: 0, description: Warnings on it plus those on the result as a whole. }
    JobSummary:
      type: object
      required: [id, case_id, status, progress, created_at, started_at, finished_at, labels, best, links]
      properties:
        id: { type: string }
        case_id: { type: string }
        status: { type: string, enum: [queued, running, succeeded, failed, canceled] }
        progress: { type: number, minimum: 0, maximum: 1 }
        stage: { type: [string, 'null'] }
        created_at: { type: string, format: date-time }
        started_at: { type: [string, 'null'], format: date-time }
        finished_at: { type: [string, 'null'], format: date-time }
        labels: { $ref: '#/components/schemas/Labels' }
        best:
          description: The best solution when the job succeeded, else `null`.
          oneOf:
            - type: 'null'
            - $ref: '#/components/schemas/BestSolution'
        links:
          type: object
          description: '`self`, `case`, and `result` when it succeeded.'
    JobList:
      type: object
      required: [items, next_page_token]
      properties:
        items: { type: array, items: { $ref: '#/components/schemas/JobSummary' } }
        next_page_token: { type: [string, 'null'], description: The next page's `page_token`; `null` on the last page. }
    EngineParameters:
      type: object
      additionalProperties: false
      description: >-
        Overrides of the method's parameters, on top of the manifest's (docs/method.md says
        what each does; the defaults are `Params::default` of crates/engine/src/params.rs, and
        a unit test keeps this list equal to it). Unknown keys and values out of range are
        `422` naming the key. Among them `bone_loss_mm`: the bone crushed along every fracture
        line, mm per side (0-3), e.g. read off the CT; `null` (the default) estimates it, 0
        assumes none (the result's `bone_loss` says which was used).
      properties:
        scales: { type: array, minItems: 1, items: { type: integer, minimum: 2, maximum: 100 } }
        b_max: { type: integer, minimum: 1, maximum: 200 }
        r_fl: { type: number, minimum: 0.1, maximum: 10 }
        min_fragment_area: { type: number, minimum: 0 }
        search: { type: string, enum: [subsets, exhaustive] }
        orientation: { type: string, enum: [consistent, both_directions] }
        sign_vector: { type: string, enum: [conormal, surface_normal] }
        line_smoothing: { type: number, minimum: 0, maximum: 20 }
        bone_loss_mm: { type: [number, 'null'], minimum: 0, maximum: 3 }
        min_interval: { type: integer, minimum: 3, maximum: 1000 }
        peak_fraction: { type: number, minimum: 0, exclusiveMaximum: 1 }
        peak_reference_percentile: { type: number, exclusiveMinimum: 0, maximum: 1 }
        subset_beam: { type: integer, minimum: 1, maximum: 200 }
        subsets_per_size: { type: integer, minimum: 0, maximum: 10000 }
        refine: { type: boolean }
        interpenetration_pruning: { type: boolean }
        interpenetration_tolerance: { type: number, minimum: 0, maximum: 1 }
        max_solutions: { type: integer, minimum: 1, maximum: 1000 }
        same_pose_mm: { type: number, exclusiveMinimum: 0 }
        same_pose_deg: { type: number, exclusiveMinimum: 0 }
        unmatched_distance: { type: number, exclusiveMinimum: 0 }
        incomplete_warning_mm: { type: number, minimum: 0 }
        ranking: { type: string, enum: [contact, frem] }
        sphere_warning: { type: boolean }
        prefer_plausible_reduction: { type: boolean }
    CreateJob:
      type: object
      required: [case_id]
      additionalProperties: false
      properties:
        case_id: { type: string, pattern: '^case_[0-9a-f]{32}$' }
        parameters: { $ref: '#/components/schemas/EngineParameters' }
        webhook:
          type: object
          required: [url, secret]
          additionalProperties: false
          description: Called once when the job finishes; body `{event, delivery_id, job}`, header `Boneset-Signature` = `sha256=` hex HMAC-SHA256 of the body with `secret`.
          properties:
            url: { type: string, format: uri }
            secret: { type: string, minLength: 16, maxLength: 256 }
        dicom_push:
          type: boolean
          description: |
            When the tenant has a DICOMweb archive configured, the best solution is stored
            there by STOW-RS once the job succeeds; `false` opts this job out. `true` for a
            tenant without an archive is an error (422).
        labels: { $ref: '#/components/schemas/Labels' }
    Job:
      type: object
      required: [id, case_id, status, progress, attempt, parameters, created_at, links]
      properties:
        id: { type: string }
        case_id: { type: string }
        status: { type: string, enum: [queued, running, succeeded, failed, canceled] }
        progress: { type: number, minimum: 0, maximum: 1 }
        stage: { type: [string, 'null'] }
        attempt: { type: integer, description: Runs started so far (a job interrupted by a crash runs again). }
        cancel_requested: { type: boolean }
        parameters: { type: object }
        created_at: { type: string, format: date-time }
        started_at: { type: [string, 'null'], format: date-time }
        finished_at: { type: [string, 'null'], format: date-time }
        error:
          description: Problem document of a failed job.
          oneOf:
            - type: 'null'
            - $ref: '#/components/schemas/Problem'
        webhook:
          type: object
          properties:
            url: { type: string }
        dicom_delivery: { $ref: '#/components/schemas/DicomDelivery' }
        labels: { $ref: '#/components/schemas/Labels' }
        links: { type: object }
    DicomDelivery:
      type: object
      description: |
        The push of the best solution into the tenant's DICOMweb archive (present when the
        tenant has one and the job did not opt out). `pending` until stored (retried with
        backoff; `answer` is the archive's last answer), `delivered` with the stored UIDs,
        `failed` with the archive's answer when it refused or every attempt failed (send it
        again with `POST /v1/jobs/{id}/dicom-push`), `skipped` when the job did not succeed.
      required: [state, attempts]
      properties:
        state: { type: string, enum: [pending, delivered, failed, skipped] }
        attempts: { type: integer, minimum: 0 }
        answer: { type: string }
        study_instance_uid: { type: string }
        series_instance_uid: { type: string }
        sop_instance_uids: { type: array, items: { type: string } }
        last_attempt_at: { type: string, format: date-time }
        next_attempt_at: { type: string, format: date-time }
    CaseFromArchive:
      type: object
      description: A DICOM SEG series to retrieve from the tenant's archive by WADO-RS.
      additionalProperties: false
      required: [dicomweb]
      properties:
        dicomweb:
          type: object
          additionalProperties: false
          required: [study_instance_uid, series_instance_uid]
          properties:
            study_instance_uid: { type: string, maxLength: 64, pattern: '^(0|[1-9][0-9]*)([.](0|[1-9][0-9]*))*$' }
            series_instance_uid: { type: string, maxLength: 64, pattern: '^(0|[1-9][0-9]*)([.](0|[1-9][0-9]*))*$' }
        labels: { $ref: '#/components/schemas/Labels' }
    StudyContext:
      type: object
      description: |
        The optional `study` object of case.json: DICOM identifiers of the source CT, all
        optional, each checked against the DICOM value it becomes (a case without it stays
        valid). Patient data: stored with the case, never logged.
      additionalProperties: false
      properties:
        study_instance_uid: { type: string, maxLength: 64, pattern: '^(0|[1-9][0-9]*)([.](0|[1-9][0-9]*))*$' }
        frame_of_reference_uid: { type: string, maxLength: 64, pattern: '^(0|[1-9][0-9]*)([.](0|[1-9][0-9]*))*$' }
        patient_id: { type: string, minLength: 1, maxLength: 64 }
        patient_name: { type: string, minLength: 1, maxLength: 64, description: 'DICOM person name, e.g. `Doe^Jane`' }
        accession_number: { type: string, minLength: 1, maxLength: 16 }
        study_date: { type: string, format: date }
    Matrix4:
      type: array
      minItems: 4
      maxItems: 4
      items:
        type: array
        minItems: 4
        maxItems: 4
        items: { type: number }
    LinesDocument:
      type: object
      required: [case_id, fragments]
      properties:
        case_id: { type: string }
        fragments:
          type: array
          items: { $ref: '#/components/schemas/FragmentLines' }
    FragmentLines:
      type: object
      required: [id, source, lines]
      properties:
        id: { type: string }
        source: { enum: [given, extracted] }
        mesh_kind: { enum: [shell, solid, open], description: The kind of mesh the lines were found on (extracted only). }
        lines:
          type: array
          items:
            type: object
            required: [points, closed]
            properties:
              points:
                type: array
                items: { type: array, items: { type: number }, minItems: 3, maxItems: 3 }
              closed: { type: boolean }
              confidence:
                type: number
                minimum: 0
                maximum: 1
                description: >-
                  Extracted lines only: the fraction of the line where the fracture surface was
                  seen on both sides, less for lines under 40 mm. Below 0.6 the line is unsure.
        error: { type: string, description: Why no line was found on the mesh (then `lines` is empty). }
    Result:
      type: object
      description: The result document (`boneset-result/1`, see case-format.md).
      required: [format, case_id, reference_fragment, excluded_fragments, warnings, solutions, stats]
      properties:
        format: { const: boneset-result/1 }
        case_id: { type: string }
        reference_fragment: { type: string }
        excluded_fragments:
          type: array
          items:
            type: object
            required: [id, reason]
            properties:
              id: { type: string }
              reason: { type: string }
        warnings:
          type: array
          items: { $ref: '#/components/schemas/Warning' }
        solutions:
          type: array
          description: The engine's ranked solutions, then the adjustments saved since (with `origin`).
          items: { $ref: '#/components/schemas/Solution' }
        stats: { type: object }
        found_lines:
          type: array
          description: >-
            The fragments whose lines the engine found on their meshes (uploaded without
            `fracture_lines`), with the lines it used, in each fragment's uploaded coordinates.
            Absent when every fragment came with its lines.
          items: { $ref: '#/components/schemas/FragmentLines' }
        mesh_kinds:
          type: object
          description: Per fragment id, the kind of mesh detected.
          additionalProperties: { enum: [shell, solid, open] }
        bone_loss:
          type: object
          description: >-
            The bone lost along the fracture lines (crushed cortex, impaction) that every
            solution assumes: each contact is held open by `mm_per_side` on either side. Stated
            by the job's `bone_loss_mm` parameter, or estimated as the width at which the
            contacts of the best solution fit best (`residuals`: per width tried, mm per side,
            the RMS distance across the contacts, mm).
          required: [mm_per_side, source]
          properties:
            mm_per_side: { type: number, minimum: 0 }
            source: { enum: [stated, estimated, none] }
            residuals:
              type: array
              items: { type: array, items: { type: number }, minItems: 2, maxItems: 2 }
        frame:
          type: object
          description: >-
            The frame of the fragments' input coordinates: what every transform maps from
            and every point of this document is in. `source: meshes`: the uploaded meshes'
            own coordinates, used as given (`axes: unspecified`). `source: volume`: the
            world coordinates of the case's labelled volume (`volume` its file name), with
            `axes` `RAS` (+x to the patient's right, +y anterior, +z superior; NIfTI's
            sform/qform, NRRD `right-anterior-superior`), `LPS` (+x left, +y posterior, +z
            superior: DICOM patient coordinates, the frame of a DICOM SEG and of 3D Slicer's
            `.seg.nrrd`) or `unspecified` (a volume without an anatomical orientation: its
            voxel axes scaled to mm). `frame_of_reference_uid` is the DICOM Frame of
            Reference of these coordinates when the case gives it (a SEG's, or
            `study.frame_of_reference_uid`).
          required: [source, axes, units]
          properties:
            source: { enum: [meshes, volume] }
            axes: { enum: [RAS, LPS, unspecified] }
            units: { const: mm }
            frame_of_reference_uid: { type: string }
            volume: { type: string }
    Origin:
      type: object
      description: Where a saved adjustment came from (absent on the engine's own solutions).
      required: [kind, from_rank, edited, locked]
      properties:
        kind: { const: adjustment }
        from_rank: { type: integer, minimum: 1 }
        edited: { type: array, items: { type: string } }
        locked: { type: array, items: { type: string } }
    Solution:
      type: object
      required: [rank, frem, transforms, merge_tree, warnings]
      properties:
        rank: { type: integer, minimum: 1 }
        frem: { type: number }
        transforms:
          type: object
          additionalProperties: { $ref: '#/components/schemas/Matrix4' }
        merge_tree: { type: string }
        warnings:
          type: array
          items: { $ref: '#/components/schemas/Warning' }
        confidence: { type: number }
        unmatched_line_mm:
          type: object
          additionalProperties: { type: number }
        origin: { $ref: '#/components/schemas/Origin' }
        frem_all:
          type: number
          description: The paper's frem (Eq. 6) over every line point; `frem` is over the partnered points only.
        contact_mm:
          type: number
          description: Fracture line with a partner, mm (each contact counted once).
        uncertainty:
          type: object
          description: Per fragment id (all but the reference), a bound on how far its pose may be off.
          additionalProperties:
            type: object
            required: [mm, deg]
            properties:
              mm: { type: number, minimum: 0 }
              deg: { type: number, minimum: 0, maximum: 180 }
        contacts:
          type: array
          description: Contacts between fragments, with the estimated gap across each (bone loss).
          items:
            type: object
            required: [fragments, length_mm, rms_mm, gap_mm]
            properties:
              fragments: { type: array, items: { type: string }, minItems: 2, maxItems: 2 }
              length_mm: { type: number }
              rms_mm: { type: number }
              gap_mm: { type: number, minimum: 0 }
        unexplained_line:
          type: array
          description: Stretches of fracture line that no other fragment explains (where a missing piece belongs).
          items: { $ref: '#/components/schemas/Stretch' }
    AdjustRequest:
      type: object
      additionalProperties: false
      properties:
        transforms:
          type: object
          description: Edited transforms (fragment input coordinates to the reconstructed frame, row-major, rigid) by fragment id.
          additionalProperties: { $ref: '#/components/schemas/Matrix4' }
        locked:
          type: array
          description: Fragments held fixed during the refinement.
          items: { type: string }
        save: { type: boolean, default: false, description: Keep the adjustment as a new solution of the job. }
    Contact:
      type: object
      required: [fragments, length_mm, rms_mm, max_mm]
      properties:
        fragments: { type: array, items: { type: string }, minItems: 2, maxItems: 2 }
        length_mm: { type: number, description: Fracture line in contact (partner within unmatched_distance), mean of both sides. }
        rms_mm: { type: number }
        max_mm: { type: number }
    Uncertainty:
      type: object
      required: [locked, translation_mm, rotation_deg]
      properties:
        locked: { type: boolean, description: Held fixed (locked or the reference fragment). }
        translation_mm: { type: [number, 'null'], description: 'One-sigma translation along the least constrained direction; null when the contacts do not hold the fragment.' }
        rotation_deg: { type: [number, 'null'] }
    Adjustment:
      type: object
      required: [saved, solution, contacts, uncertainty, measures]
      properties:
        saved: { type: boolean }
        solution: { $ref: '#/components/schemas/Solution' }
        contacts: { type: array, items: { $ref: '#/components/schemas/Contact' } }
        uncertainty:
          type: object
          additionalProperties: { $ref: '#/components/schemas/Uncertainty' }
        measures: { $ref: '#/components/schemas/ClinicalMeasures' }
    Measure:
      type: object
      required: [value, undefined_reason]
      properties:
        value: { type: [number, 'null'] }
        undefined_reason: { type: [string, 'null'] }
    ClinicalMeasures:
      type: object
      required: [head_shaft_angle_deg, head_retroversion_deg, head_height_above_greater_tuberosity_mm, head_radius_mm, roles, displacement]
      properties:
        head_shaft_angle_deg: { $ref: '#/components/schemas/Measure' }
        head_retroversion_deg: { $ref: '#/components/schemas/Measure' }
        head_height_above_greater_tuberosity_mm: { $ref: '#/components/schemas/Measure' }
        head_radius_mm: { type: [number, 'null'] }
        roles:
          type: object
          additionalProperties: { type: string, enum: [shaft, head, greater_tuberosity, lesser_tuberosity, other] }
        displacement:
          type: object
          additionalProperties:
            type: object
            required: [translation_mm, rotation_deg]
            properties:
              translation_mm: { type: number }
              rotation_deg: { type: number }
    Measures:
      allOf:
        - $ref: '#/components/schemas/ClinicalMeasures'
        - type: object
          required: [job_id, rank]
          properties:
            job_id: { type: string }
            rank: { type: integer, minimum: 1 }
    Warning:
      type: object
      required: [code, message]
      properties:
        code:
          type: string
          description: >-
            Stable code: `incomplete_reconstruction` (a piece is missing; `stretches` says where),
            `ambiguous_solution`, `low_margin`, `uncertain_pose`, `role_inferred`,
            `found_lines_unsure` (a fragment's lines were found on its mesh with low confidence:
            check them with `getCaseFractureLines`), `implausible_reduction` (the fragments lie
            in place, as in a segmentation, and the best solution turns one by more than 90
            degrees from there: likely matched upside down). Clients should
            tolerate codes added later.
        message: { type: string }
        stretches:
          type: array
          items: { $ref: '#/components/schemas/Stretch' }
    Stretch:
      type: object
      description: A stretch of one fragment's fracture line, in the fragment's uploaded coordinates.
      required: [fragment, line, length_mm, start, middle, end]
      properties:
        fragment: { type: string }
        line: { type: integer, minimum: 0, description: Index into the fragment's fracture_lines. }
        length_mm: { type: number }
        start: { type: array, items: { type: number }, minItems: 3, maxItems: 3 }
        middle: { type: array, items: { type: number }, minItems: 3, maxItems: 3 }
        end: { type: array, items: { type: number }, minItems: 3, maxItems: 3 }
